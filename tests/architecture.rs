//! The architecture invariant of `src/lib.rs`: data flows one way (surface + image → litho → slice
//! → printer), so a module names only the modules upstream of it. Read from the sources: every
//! `crate::<module>` outside comments, per top-level module.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The modules each top-level module may name (besides itself).
fn allowed() -> BTreeMap<&'static str, &'static [&'static str]> {
    BTreeMap::from([
        ("mesh", &[][..]),
        ("litho", &["mesh"][..]),
        ("job", &[][..]),
        ("slice", &["mesh", "litho", "job"][..]),
        ("preview", &["mesh", "litho"][..]),
        ("printer", &["job", "slice"][..]),
        ("farm", &["mesh", "litho", "job", "slice", "preview", "printer"][..]),
    ])
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap()) {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The top-level modules `crate::` paths in `source` name, comments left out.
fn named_modules(source: &str) -> BTreeSet<String> {
    let mut named = BTreeSet::new();
    for line in source.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            let after = &rest[at + "crate::".len()..];
            let name: String = after.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
            // `crate::{a, b}` groups are not used here; a bare `crate::` would name nothing.
            if !name.is_empty() {
                named.insert(name);
            }
            rest = after;
        }
    }
    named
}

#[test]
fn each_module_names_only_the_modules_upstream_of_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let allowed = allowed();
    let mut broken = Vec::new();
    for (module, may) in &allowed {
        let mut files = Vec::new();
        let dir = src.join(module);
        if dir.is_dir() {
            rust_files(&dir, &mut files);
        }
        let file = src.join(format!("{module}.rs"));
        if file.is_file() {
            files.push(file);
        }
        assert!(!files.is_empty(), "module {module} has no sources");
        for f in files {
            for named in named_modules(&std::fs::read_to_string(&f).unwrap()) {
                if named != *module && allowed.contains_key(named.as_str()) && !may.contains(&named.as_str())
                {
                    broken.push(format!("{} names crate::{named}", f.strip_prefix(&src).unwrap().display()));
                }
            }
        }
    }
    assert!(broken.is_empty(), "arrows that run the wrong way:\n{}", broken.join("\n"));
}

#[test]
fn every_top_level_module_is_placed() {
    // A new module must take its place in the order above, or the check would not see it.
    let lib = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let declared: BTreeSet<&str> =
        lib.lines().filter_map(|l| l.strip_prefix("pub mod ")).map(|l| l.trim_end_matches(';')).collect();
    let placed: BTreeSet<&str> = allowed().keys().copied().collect();
    assert_eq!(declared, placed);
}

#[test]
fn the_check_sees_a_wrong_arrow() {
    // The reader itself: a path in code counts, one in a comment does not.
    let named =
        named_modules("use crate::printer::driver; // crate::farm drives it\nlet x = crate::mesh::io::read;");
    assert_eq!(named, BTreeSet::from(["printer".to_string(), "mesh".to_string()]));
}
