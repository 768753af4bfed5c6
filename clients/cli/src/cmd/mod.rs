//! One module per subcommand: each has an `Args` (clap) and a `run`.

pub mod bench;
pub mod classify;
pub mod describe;
pub mod inspect;
pub mod models;
