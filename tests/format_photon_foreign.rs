//! `.photon` against a reader and writer nobody here wrote: PyPI's `pyphotonfile` (GPLv3, run as a
//! tool, never copied). Its own template `newfile.photon` reads with the values its header holds,
//! and its layer, one pixel short of the panel, is refused by both; a file pyphotonfile writes from
//! images reads back to exactly those images; a ring sliced for the `photon` profile decodes in pyphotonfile to exactly our masks.
//! Each test skips, saying so, where python3 with pyphotonfile, numpy 1 and Pillow is not installed
//! (`scripts/test` installs them where pip can).

use lampshade::slice::format::{self, mask_runs, Format};
use lampshade::slice::profile::Profiles;
use lampshade::slice::{job_header, slice_mesh, SliceOptions};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::solids;

/// The Photon's panel: pyphotonfile decodes rows of 1440 pixels, 2560 rows.
const W: u64 = 1440;
const H: u64 = 2560;

/// Reads a `.photon` with pyphotonfile and prints its header and, per layer, the lit pixel count
/// and the SHA-256 of the lit bitmap (one byte 0/1 per pixel, row order).
const READ_PY: &str = r#"
import sys, json, hashlib
import numpy as np
from pyphotonfile import Photon
from pyphotonfile.photonfile import rle_to_imgarray
p = Photon(sys.argv[1])
layers = []
for l in p.layers:
    b = (rle_to_imgarray(l._data) > 0).astype(np.uint8)
    layers.append({"lit": int(b.sum()), "sha": hashlib.sha256(b.tobytes()).hexdigest(),
                   "thickness": l.layer_thickness, "exposure": l.exposure_time})
print(json.dumps({"res": [p._resolution_x, p._resolution_y], "bed": [p._bed_x, p._bed_y, p._bed_z],
                  "layer_height": p.layer_height, "exposure": p.exposure_time,
                  "bottom_exposure": p.exposure_time_bottom, "off": p.off_time,
                  "bottom_layers": p.bottom_layers, "layers": layers}))
"#;

/// Writes a `.photon` with pyphotonfile from drawn images (a disc growing layer by layer beside a
/// bar) and prints each image's lit count and bitmap SHA-256, as READ_PY does.
const WRITE_PY: &str = r#"
import sys, json, hashlib, os
import numpy as np
from PIL import Image
from pyphotonfile import Photon
out, tmp = sys.argv[1], sys.argv[2]
p = Photon()
p.exposure_time, p.exposure_time_bottom, p.bottom_layers, p.off_time = 7.5, 55.0, 2, 5.0
yy, xx = np.mgrid[0:2560, 0:1440]
shas = []
for i in range(6):
    img = np.zeros((2560, 1440), dtype=np.uint8)
    img[((yy - 1200) ** 2 + (xx - 700) ** 2) < (100 + 60 * i) ** 2] = 255
    img[300:340 + 10 * i, 100:1300] = 255
    path = os.path.join(tmp, "%02d.png" % i)
    Image.fromarray(img).save(path)
    p.append_layer(path)
    b = (img > 0).astype(np.uint8)
    shas.append({"lit": int(b.sum()), "sha": hashlib.sha256(b.tobytes()).hexdigest()})
p.write(out)
print(json.dumps(shas))
"#;

/// The template pyphotonfile ships, or why the test cannot run.
fn pyphotonfile() -> Result<PathBuf, String> {
    // pyphotonfile's RLE decoder overflows under numpy 2 (`data & ~(1 << 7)` on uint8).
    let probe = "import numpy, PIL, os, pyphotonfile; \
                 assert numpy.__version__ < '2', 'pyphotonfile needs numpy 1, found ' + numpy.__version__; \
                 print(os.path.join(os.path.dirname(pyphotonfile.__file__), 'newfile.photon'))";
    match Command::new("python3").args(["-c", probe]).output() {
        Ok(o) if o.status.success() => Ok(PathBuf::from(String::from_utf8_lossy(&o.stdout).trim())),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("").to_string()),
        Err(e) => Err(format!("python3: {e}")),
    }
}

macro_rules! need_pyphotonfile {
    () => {
        match pyphotonfile() {
            Ok(p) => p,
            Err(why) => {
                eprintln!("skipped: python3 with pyphotonfile, numpy 1 and Pillow is not available ({why})");
                return;
            }
        }
    };
}

fn python(script: &str, args: &[&Path]) -> serde_json::Value {
    let out = Command::new("python3").arg("-c").arg(script).args(args).output().unwrap();
    assert!(out.status.success(), "pyphotonfile failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// (lit pixels, SHA-256 of the 0/1 bitmap) of a mask, as the Python side computes them.
fn lit_and_sha(mask: &[u8]) -> (u64, String) {
    let mut bitmap = Vec::with_capacity((W * H) as usize);
    let mut lit = 0;
    for (g, n) in mask_runs(mask).unwrap() {
        let on = u8::from(g > 0);
        lit += on as u64 * n as u64;
        bitmap.resize(bitmap.len() + n as usize, on);
    }
    assert_eq!(bitmap.len() as u64, W * H, "the mask fills the panel");
    let sha = Sha256::digest(&bitmap).iter().map(|b| format!("{b:02x}")).collect();
    (lit, sha)
}

#[test]
fn the_photon_file_pyphotonfile_ships_reads_as_its_header_states_and_its_short_layer_is_refused() {
    let template = need_pyphotonfile!();
    let mut r = format::open(&template).unwrap();
    let h = r.header().clone();
    assert_eq!(h.format.format, Format::Photon);
    assert_eq!(h.resolution_px, [1440, 2560]);
    assert_eq!([h.display_mm[0], h.display_mm[1], h.z_max_mm], [67.5, 120.0, 150.0]);
    assert_eq!(h.layer_height_mm, 0.05);
    assert_eq!(
        (h.settings.exposure_s, h.settings.bottom_exposure_s, h.settings.light_off_s),
        (8.0, 90.0, 6.5)
    );
    assert_eq!((h.settings.bottom_layers, h.layers), (8, 1));
    let sizes: Vec<(u32, u32)> = r.previews().unwrap().iter().map(|p| p.dimensions()).collect();
    assert_eq!(sizes, [(543, 386), (199, 131)], "both previews decode at the sizes the file gives");
    // Its one layer is all lit but one pixel short of the panel: strict, we say so and where, as
    // pyphotonfile does (its decoder cannot shape the pixels into the panel).
    let e = r.layer(0).expect_err("a layer one pixel short is refused").to_string();
    assert!(e.contains("newfile.photon") && e.contains("3686399") && e.contains("layer 0"), "{e}");
    let out = Command::new("python3").arg("-c").arg(READ_PY).arg(&template).output().unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("3686399"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_photon_pyphotonfile_writes_reads_back_to_its_images() {
    let _ = need_pyphotonfile!();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drawn.photon");
    let images = python(WRITE_PY, &[&path, dir.path()]);
    let images = images.as_array().unwrap();
    let mut r = format::open(&path).unwrap();
    let h = r.header().clone();
    assert_eq!((h.layers, r.layer_count()), (6, 6));
    assert_eq!(
        (h.settings.exposure_s, h.settings.bottom_exposure_s, h.settings.bottom_layers),
        (7.5, 55.0, 2)
    );
    assert_eq!(h.settings.light_off_s, 5.0);
    let mut last = 0;
    for (i, want) in images.iter().enumerate() {
        let l = r.layer(i as u32).unwrap();
        let (lit, sha) = lit_and_sha(&l.mask);
        assert_eq!(
            (lit, sha.as_str()),
            (want["lit"].as_u64().unwrap(), want["sha"].as_str().unwrap()),
            "layer {i}"
        );
        assert!(lit > last, "the drawn disc grows");
        last = lit;
        let want_exposure = if i < 2 { 55.0 } else { 7.5 };
        assert_eq!(r.layer_settings(i as u32).unwrap().exposure_s, want_exposure, "layer {i}");
    }
}

#[test]
fn a_ring_sliced_for_the_photon_decodes_in_pyphotonfile_to_our_masks() {
    let _ = need_pyphotonfile!();
    let profiles = Profiles::builtin();
    let printer = profiles.printer("photon").unwrap();
    assert_eq!(printer.resolution_px, [W as u32, H as u32]);
    assert_eq!(printer.format, Format::Photon);
    let m = profiles.material("standard").unwrap();
    let mesh = solids::closed_ring(20.0, 2.0, 1.5, 256);
    let opts = SliceOptions { layer_height_mm: Some(0.1), aa: 1 };
    let mut layers = Vec::new();
    let s = slice_mesh(&mesh, printer, m, &opts, |l| {
        layers.push(l.layer);
        Ok(())
    })
    .unwrap();
    let header = job_header(printer, "standard", m, 0.1, 1, Some(&s));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ring.photon");
    let mut w = format::create(&path, &header).unwrap();
    for l in &layers {
        w.write_layer(l).unwrap();
    }
    let previews = [image::RgbImage::new(400, 300), image::RgbImage::new(200, 125)];
    w.finish(&header, &previews).unwrap();

    let py = python(READ_PY, &[&path]);
    assert_eq!(py["res"], serde_json::json!([W, H]));
    assert_eq!(py["bottom_layers"].as_u64().unwrap(), header.settings.bottom_layers as u64);
    assert_eq!(py["exposure"].as_f64().unwrap() as f32, header.settings.exposure_s);
    assert_eq!(py["bottom_exposure"].as_f64().unwrap() as f32, header.settings.bottom_exposure_s);
    let got = py["layers"].as_array().unwrap();
    assert_eq!(got.len(), layers.len());
    assert!(layers.len() >= 10);
    for (l, g) in layers.iter().zip(got) {
        let (lit, sha) = lit_and_sha(&l.mask);
        assert!(lit > 1000, "layer {} is lit", l.index);
        assert_eq!(
            (lit, sha.as_str()),
            (g["lit"].as_u64().unwrap(), g["sha"].as_str().unwrap()),
            "layer {}",
            l.index
        );
        // Each layer is as thick as the job's layers (its stored height is its bottom).
        assert!(
            (g["thickness"].as_f64().unwrap() - 0.1).abs() < 1e-4,
            "layer {}: {}",
            l.index,
            g["thickness"]
        );
    }
}
