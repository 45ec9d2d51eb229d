//! On-disk contracts shared by the PGCM scorer (`pgcm`), the NRSeg trainer (`nrseg`) and the
//! fixture-world generator.
//!
//! Everything that crosses a process boundary as a file is described here once: the nuScenes
//! tables and their in-memory index, the map-expansion JSON, the Parquet score manifest and the
//! fixture world's drift truth. Readers and writers on both sides use these types, so a change to
//! a format is a change in one place.

pub mod atomic;
pub mod drift;
pub mod error_text;
pub mod limits;
pub mod manifest;
pub mod map_expansion;
pub mod nuscenes;
pub mod output;
pub mod roots;
pub mod run_lock;
pub mod splits;
pub mod token;
pub mod validate;

pub use token::Token;
