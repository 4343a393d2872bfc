//! Elegoo `.goo` (spec V1.2): writer and reader.

use crate::printer::job::LayerSource;
use std::path::Path;

/// Open a `.goo` file as a job the printer link can stream, layers read on demand.
pub fn open_job(path: &Path) -> anyhow::Result<Box<dyn LayerSource>> {
    anyhow::bail!("{}: .goo reading is not implemented yet", path.display())
}
