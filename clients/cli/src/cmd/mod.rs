//! One module per subcommand: each has an `Args` (clap) and a `run`.

pub mod bag;
pub mod bench;
pub mod classify;
pub mod describe;
pub mod eval;
pub mod inspect;
pub mod map;
pub mod models;
pub mod profile;
pub mod query;
pub mod stats;
pub mod train_projection;
pub mod up;
pub mod watch;
