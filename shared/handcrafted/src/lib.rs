//! # dejavu-handcrafted
//!
//! Hand-crafted baselines: GIST, dense SIFT, vocabularies (k-means, PCA, GMM), BoVW, VLAD and Fisher vector encodings.
