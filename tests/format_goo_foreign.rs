//! The `.goo` writer checked by a reader nobody here wrote: crates.io `msla_format` (mslicer's
//! authors), built as its own small program in tests/foreign/msla-goo (its own lock file: it pins
//! `image = "=0.25.6"`, which would otherwise downgrade the product's). It must read every layer of
//! a real slice, with the header's display and settings, each layer covering exactly the display,
//! the same grey sum as the project's own runs and a checksum that holds.

use lampshade::slice::format;
use lampshade::slice::profile::Profiles;
use lampshade::slice::{slice_to_file, SliceOptions};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::solids;

/// The checker, built once per target dir (cargo's own lock makes parallel builds wait).
fn checker() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let manifest = root.join("tests/foreign/msla-goo/Cargo.toml");
    let target = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("msla-goo");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["build", "--quiet", "--locked", "--manifest-path"])
        .arg(&manifest)
        .arg("--target-dir")
        .arg(&target)
        .output()
        .expect("run cargo");
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        // Without the registry (an offline machine without the crate cached) there is no checker.
        if err.contains("failed to download") || err.contains("offline") || err.contains("failed to get") {
            eprintln!("SKIPPED: msla_format is not available here: {err}");
            return None;
        }
        panic!("building the msla_format checker failed:\n{err}");
    }
    Some(target.join("debug/msla-goo-check"))
}

#[test]
fn msla_format_reads_every_layer_of_a_sliced_goo() {
    let Some(check) = checker() else { return };
    let p = Profiles::builtin();
    let (printer, m) = (p.printer("generic-4k").unwrap(), p.material("standard").unwrap());
    assert_eq!(printer.format, format::Format::Goo);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ring.goo");
    // 40 layers of a 30 mm ring, anti-aliased: grey edges, bottom and transition layers.
    let mesh = solids::closed_ring(15.0, 2.0, 2.0, 256);
    let opts = SliceOptions { layer_height_mm: Some(0.05), aa: 8 };
    let s = slice_to_file(&mesh, printer, "standard", m, &opts, |_| Vec::new(), &out, |_| Ok(())).unwrap();
    let o = Command::new(&check).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split_whitespace().collect();
    assert_eq!(&head[1..4], &["3840", "2400", "40"], "{text}");
    assert_eq!(head[4].parse::<f32>().unwrap(), 0.05);
    assert_eq!(head[5].parse::<f32>().unwrap(), m.exposure_s as f32);
    assert_eq!(head[6].parse::<f32>().unwrap(), m.bottom_exposure_s as f32);
    assert_eq!(head[7].parse::<u32>().unwrap(), m.bottom_layers);
    assert_eq!(head[8], "8");
    assert_eq!(head[9..].join(" "), printer.name);

    let mut ours = format::open(&out).unwrap();
    let mut n = 0;
    for (i, line) in lines.enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!((f[0], f[1].parse::<usize>().unwrap()), ("layer", i));
        let layer = ours.layer(i as u32).unwrap();
        let (z, exposure, pwm): (f32, f32, u8) =
            (f[2].parse().unwrap(), f[3].parse().unwrap(), f[4].parse().unwrap());
        assert_eq!((z, exposure, pwm), (layer.z_mm, layer.exposure_s, layer.pwm), "layer {i}");
        let (pixels, grey): (u64, u64) = (f[5].parse().unwrap(), f[6].parse().unwrap());
        assert_eq!(pixels, 3840 * 2400, "layer {i} covers the display");
        let own: u64 =
            format::mask_runs(&layer.mask).unwrap().iter().map(|&(g, n)| g as u64 * n as u64).sum();
        assert_eq!(grey, own, "layer {i}: the same grey sum");
        assert!(grey > 0);
        assert_eq!(f[7], "true", "layer {i}: checksum");
        n += 1;
    }
    assert_eq!(n, s.layers);
}
