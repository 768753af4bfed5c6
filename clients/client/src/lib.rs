//! # dejavu-client
//!
//! The client library a SLAM backend links: connect, subscribe to loop closures, query the map.
