//! # dejavu-eval
//!
//! Offline evaluation: dataset manifests, ground truth, the matching protocol, PR curves, AP, recall@K, plots and reports.
