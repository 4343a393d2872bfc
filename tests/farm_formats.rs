//! A farm of printers in different formats (issue 29): each job is sliced for the printer that
//! prints it, in that printer's format, and printed from that file — the real daemon, real stages,
//! two mock printers whose profiles name `.goo` and `.ctb`.

mod common;

use common::farm::{FarmOptions, FarmRig as Rig};
use std::fs;

#[test]
fn two_printers_of_different_formats_each_print_a_job_in_their_own() {
    // One generation worker: the second job is sliced once the first is queued, so the farm sees
    // the first printer busy (its print takes a few seconds at this time scale) and slices the
    // second for the other.
    let rig = Rig::new(FarmOptions { printers: 2, workers: 1, time_scale: 0.05, ..FarmOptions::default() });
    // The rig's printers are p0 and p1 on generic-4k (the mocks announce that model); p1's own
    // overrides make it a .ctb v4 printer, so the farm has two slice targets in two formats.
    let cfg = fs::read_to_string(&rig.cfg)
        .unwrap()
        .replace("name = \"p1\"\n", "name = \"p1\"\noverrides = { format = \"ctb\", format_version = 4 }\n");
    assert!(cfg.contains("format_version = 4"));
    fs::write(&rig.cfg, cfg).unwrap();
    let _d = rig.start();
    rig.drop_pair("first", 6.0, false);
    rig.wait_for("the first job queued or printing", 60.0, |r| {
        r.records("work")
            .iter()
            .chain(r.records("done").iter())
            .any(|j| j.stem == "first" && j.layers.is_some())
    });
    rig.drop_pair("second", 6.0, false);
    rig.wait_for("2 done", 90.0, |r| r.records("done").len() == 2);
    let done = rig.records("done");
    let mut seen = Vec::new();
    for r in &done {
        let dir = rig.root.join("done").join(&r.id);
        let name = r.job_file_name().to_string();
        let (profile, printer) = (r.profile.clone().unwrap(), r.printer.clone().unwrap());
        let want = if profile == "generic-4k" { ("job.goo", "p0") } else { ("job.ctb", "p1") };
        assert_eq!((name.as_str(), printer.as_str()), want, "{}: sliced for {profile}", r.id);
        let file = lampshade::slice::format::open(&dir.join(&name)).unwrap();
        assert_eq!(file.header().format.to_string(), if name.ends_with("ctb") { ".ctb v4" } else { ".goo" });
        assert_eq!(
            fs::read_dir(&dir)
                .unwrap()
                .filter(|e| { e.as_ref().unwrap().file_name().to_string_lossy().starts_with("job.") })
                .count(),
            1,
            "{}: one job file",
            r.id
        );
        rig.assert_printed_once(r);
        seen.push(printer);
    }
    seen.sort();
    assert_eq!(seen, ["p0", "p1"], "each printer printed one job");
}
