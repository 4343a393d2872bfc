//! The name a print's job file gets on a printer's storage: what file printers share, so a restart
//! recognises its own print whichever back end put it there.

use crate::slice::format::Format;
use std::path::Path;

/// Every job file the daemon puts on a printer starts with this (old ones are recognised by it).
pub const FILE_PREFIX: &str = "lampshade-";

fn stem_for(print_id: &str) -> String {
    let id: String = print_id
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .take(48)
        .collect();
    format!("{FILE_PREFIX}{id}")
}

/// The file name a print's job gets on the printer (`lampshade-<print id>.<ext>`, safe on FAT).
pub fn file_name_for(print_id: &str, format: Format) -> String {
    format!("{}.{}", stem_for(print_id), format.extension())
}

/// Whether `name` (a bare file name or a path the printer reports) is print `print_id`'s job file,
/// in any format.
pub fn is_file_of(print_id: &str, name: &str) -> bool {
    let base = name.rsplit('/').next().unwrap_or(name);
    let p = Path::new(base);
    Format::from_path(p).is_some()
        && p.file_stem().and_then(|s| s.to_str()) == Some(stem_for(print_id).as_str())
}

/// Whether `name` is a job file (or a partial upload) the daemon put there.
pub fn is_ours(name: &str) -> bool {
    let base = name.rsplit('/').next().unwrap_or(name);
    base.starts_with(FILE_PREFIX) || base.starts_with(&format!(".{FILE_PREFIX}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_safe_and_recognised_in_any_format() {
        let n = file_name_for("job 7/copy 1", Format::Ctb);
        assert_eq!(n, "lampshade-job_7_copy_1.ctb");
        assert!(is_file_of("job 7/copy 1", &n));
        assert!(is_file_of("job 7/copy 1", "/usb/lampshade-job_7_copy_1.goo"));
        assert!(!is_file_of("job 7/copy 1", "lampshade-job_7_copy_1.stl"));
        assert!(!is_file_of("job 7", &n));
        assert!(is_ours(&n) && is_ours(".lampshade-x.part") && !is_ours("benchy.ctb"));
    }
}
