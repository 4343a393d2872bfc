//! `lampshade printers` lists every built-in with its job file format and the refused printers;
//! `lampshade slice` refuses those by name and writes nothing (the real binary).

mod common;

fn lampshade(args: &[&str]) -> (bool, String, String) {
    let out = common::lampshade().args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// The lines of `out` from the one starting `heading` up to the next unindented one.
fn section<'a>(out: &'a str, heading: &str) -> Vec<&'a str> {
    out.lines().skip_while(|l| !l.starts_with(heading)).skip(1).take_while(|l| l.starts_with("  ")).collect()
}

#[test]
fn printers_lists_thirty_printers_with_their_formats_and_the_refused_ones() {
    let (ok, out, err) = lampshade(&["printers"]);
    assert!(ok, "{err}");
    let printers = section(&out, "Printers");
    assert!(printers.len() >= 30, "{} printers:\n{out}", printers.len());
    let line = |key: &str| {
        printers
            .iter()
            .find(|l| l.split_whitespace().next() == Some(key))
            .unwrap_or_else(|| panic!("{key} missing from:\n{out}"))
            .to_string()
    };
    for l in &printers {
        let last = l.rsplit("  ").next().unwrap().trim();
        assert!(last.starts_with('.'), "no format at the end of {l:?}");
    }
    for (key, format) in [
        ("mars", ".ctb v3"),
        ("mars2-pro", ".ctb v4"),
        ("saturn", ".ctb v3"),
        ("mars4-ultra", ".goo"),
        ("saturn3-ultra", ".goo"),
        ("jupiter-se", ".goo"),
        ("sonic-mini-8k-s", ".prz"),
        ("photon", ".photon"),
        ("photon-mono-x-6k", ".pwmb v516"),
        ("photon-mono-m5s", ".pm5s"),
        ("sl1s", ".sl1s"),
        ("ld-002h", ".ctb v3"),
        ("epax-x10", ".ctb v3"),
        ("generic-4k", ".goo"),
    ] {
        let l = line(key);
        assert!(l.ends_with(format), "{key}: {l:?}");
    }
    assert!(line("saturn3-ultra").contains("11520 × 5120"), "{out}");
    assert!(!printers.iter().any(|l| l.contains("saturn2") || l.contains("refused")), "{out}");

    let refused = section(&out, "Refused printers");
    for key in ["saturn2", "mars3", "jupiter", "sonic-mighty-revo", "saturn4-ultra", "mars5-ultra"] {
        let l = refused.iter().find(|l| l.split_whitespace().next() == Some(key));
        let l = l.unwrap_or_else(|| panic!("{key} not refused in:\n{out}"));
        assert!(l.ends_with("refused: encrypted .ctb"), "{l}");
    }
    let s2 = refused.iter().find(|l| l.contains("saturn2")).unwrap();
    assert!(s2.contains("Elegoo Saturn 2") && s2.contains("7680 × 4320"), "{s2}");
}

#[test]
fn slicing_for_a_refused_printer_fails_naming_why_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let stl = dir.path().join("ring.stl");
    common::write_stl(&stl, &common::solids::closed_ring(20.0, 2.0, 0.3, 64));
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    for out in ["job.ctb", "job.goo"] {
        let out = out_dir.join(out);
        let report = out_dir.join("slice.json");
        let (ok, stdout, err) = lampshade(&[
            "slice",
            "--mesh",
            stl.to_str().unwrap(),
            "--printer",
            "saturn2",
            "--out",
            out.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
            "--png-dir",
            out_dir.join("layers").to_str().unwrap(),
        ]);
        assert!(!ok, "{stdout}{err}");
        for want in ["Elegoo Saturn 2", "refused", "encrypted .ctb", "reverse engineering", "`direct`"] {
            assert!(err.contains(want), "{want:?} missing from: {err}");
        }
        let left: Vec<_> = std::fs::read_dir(&out_dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert!(left.is_empty(), "written for a refused printer: {left:?}");
    }
    // The same ring slices for a printer whose format is open: the refusal is what stopped it.
    let goo = out_dir.join("job.goo");
    let (ok, _, err) = lampshade(&[
        "slice",
        "--mesh",
        stl.to_str().unwrap(),
        "--printer",
        "generic-4k",
        "--out",
        goo.to_str().unwrap(),
    ]);
    assert!(ok && goo.exists(), "{err}");
}
