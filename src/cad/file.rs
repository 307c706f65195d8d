//! A CAD file from the disk, under a size bound.

use super::{parse_cad, CadError, CadModel};
use std::io::Read;
use std::path::Path;

/// The largest CAD file read (a 140-face part is 300 kB; a fine STL of a
/// face a few tens of MB).
pub(crate) const MAX_CAD_BYTES: u64 = 512 << 20;

/// Reads and parses a STEP or STL file; errors are sentences (with the
/// file's line where there is one), the caller adds the path.
pub fn read_cad_file(path: &Path) -> Result<CadModel, CadError> {
    let file = std::fs::File::open(path)
        .map_err(|e| CadError::new(format!("cannot read the CAD file: {e}")))?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    if len > MAX_CAD_BYTES {
        return Err(CadError::new(format!(
            "the CAD file is {len} bytes, more than the {} MiB freeformd reads",
            MAX_CAD_BYTES >> 20
        )));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(MAX_CAD_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| CadError::new(format!("cannot read the CAD file: {e}")))?;
    if bytes.len() as u64 > MAX_CAD_BYTES {
        return Err(CadError::new(format!(
            "the CAD file goes on past {} MiB, the most freeformd reads",
            MAX_CAD_BYTES >> 20
        )));
    }
    if bytes.is_empty() {
        return Err(CadError::new("the CAD file is empty"));
    }
    parse_cad(&bytes)
}
