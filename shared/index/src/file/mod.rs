//! The durable map file: an append-only file of checksummed records behind a checksummed
//! header. The format, the recovery rules and what each flush policy guarantees are specified in
//! `docs/MAPFILE.md`; this module is the one implementation of that document.

mod codec;
mod durable;
mod error;
mod flush;
mod load;
mod mapfile;
mod rewrite;

pub use codec::{
    FORMAT_VERSION, FORMAT_VERSION_1, FORMAT_VERSION_2, FORMAT_VERSION_3, MAGIC, record_len,
    record_len_as,
};
pub use durable::{DurableMap, INDEX_SAVE_EVERY, InsertError};
pub use error::MapFileError;
pub use flush::{FlushPolicy, FlushPolicyParseError};
pub use load::{LoadReport, TornTail};
pub use mapfile::MapFile;
pub use rewrite::Merged;
