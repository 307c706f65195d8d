//! Layer 0: helpers that know nothing of CMMs or of the rest of the crate.
//! Nothing here imports `crate::` outside `util`.

pub mod backoff;
pub mod cli_docs;
pub mod closed_set;
pub mod episode;
pub mod fs;
pub mod num;
pub mod rt;
pub mod stdout;
pub mod text;
pub mod time;
pub mod trig;
pub mod unix;
pub mod vec3;
