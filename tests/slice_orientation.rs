//! The part as printed is the model, not its mirror: an "F" in relief on a slab, sliced by the real
//! binary, each layer image placed on the panel as the printer shows it, the part taken off the
//! plate and turned over, compared with the model up to a turn about the vertical axis.

use lampshade::slice::format::goo::{decode_runs, GooReader};
use std::collections::BTreeSet;
use std::path::Path;

mod common;

type Cells = BTreeSet<[i32; 3]>;

/// The model in the plate's frame (x right, y away, z up), 1 mm cells: an 11 × 8 × 1 slab with an
/// "F" two cells high on top, reading from above with its stem on the left and its bars to the right.
fn f_block() -> Cells {
    let mut c = Cells::new();
    for x in 0..11 {
        for y in 0..8 {
            c.insert([x, y, 0]);
        }
    }
    for z in 1..3 {
        for y in 1..7 {
            c.insert([2, y, z]); // stem
        }
        for x in 3..6 {
            c.insert([x, 6, z]); // top bar
        }
        for x in 3..5 {
            c.insert([x, 3, z]); // middle bar
        }
    }
    c
}

/// Shift so the smallest coordinate on each axis is 0.
fn normalised(c: impl IntoIterator<Item = [i32; 3]>) -> Cells {
    let v: Vec<[i32; 3]> = c.into_iter().collect();
    let min = [0, 1, 2].map(|k| v.iter().map(|p| p[k]).min().unwrap());
    v.into_iter().map(|p| [p[0] - min[0], p[1] - min[1], p[2] - min[2]]).collect()
}

/// The model turned by `quarters` quarter turns about z, mirrored in x first when `mirror`.
fn moved(c: &Cells, quarters: u32, mirror: bool) -> Cells {
    normalised(c.iter().map(|&[x, y, z]| {
        let (mut x, mut y) = (if mirror { -x } else { x }, y);
        for _ in 0..quarters {
            (x, y) = (-y, x);
        }
        [x, y, z]
    }))
}

/// Slice the F block with printer profile `printer` from `config`; returns the printed cells.
fn printed(dir: &Path, config: &str, printer: &str) -> (Cells, bool, String) {
    // The mesh frame is the plate's (x, −z, y) turned back: mesh (x, y, z) = plate (x, z, −y).
    let cells: Vec<[i32; 3]> = f_block().iter().map(|&[x, y, z]| [x, z, -y - 1]).collect();
    let mesh = common::solids::voxels(&cells, [1.0, 1.0, 1.0]);
    let stl = dir.join("f.stl");
    lampshade::mesh::io::write_stl(&stl, &mesh).unwrap();
    let cfg = dir.join("lampshade.toml");
    std::fs::write(&cfg, config).unwrap();
    let out = dir.join(format!("{printer}.goo"));
    let run = common::lampshade()
        .args(["slice", "--mesh"])
        .arg(&stl)
        .args(["--printer", printer, "--layer-height", "0.1", "--aa", "1", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    assert!(run.status.success(), "{stderr}");

    let mut goo = GooReader::open(&out).unwrap();
    let h = goo.header().clone();
    let (w, rows) = (h.x_resolution as usize, h.y_resolution as usize);
    let (px, py) = (h.x_size_mm as f64 / w as f64, h.y_size_mm as f64 / rows as f64);
    let layer_h = h.layer_thickness_mm as f64;
    let mut points: Vec<[f64; 3]> = Vec::new();
    for k in 0..goo.layer_count() {
        let (_, data) = goo.read_layer(k).unwrap();
        let mut img = Vec::with_capacity(w * rows);
        decode_runs(&data, |g, n| img.extend(std::iter::repeat_n(g, n as usize))).unwrap();
        for (i, &g) in img.iter().enumerate() {
            if g < 128 {
                continue;
            }
            let (c, r) = (i % w, i / w);
            // The panel as the printer shows it, seen from above (from the plate): column 0 at the
            // left, row 0 along the back edge, the image reading as a picture does.
            let (x, y) = ((c as f64 + 0.5) * px, (rows - r) as f64 * py - 0.5 * py);
            // Layer k hangs k layers below the plate; taken off and turned over (a half turn
            // about x) it stands on the plate side: (x, y, −z) becomes (x, −y, z).
            let z = (k as f64 + 0.5) * layer_h;
            points.push([x, -y, z]);
        }
    }
    // 1 mm cells from the lowest sample centre (which is 0.05 mm inside the part's corner): each
    // holds 1000 samples (pixels of 0.1 mm, layers of 0.1 mm) and is filled if most are lit.
    let min = [0, 1, 2].map(|k| points.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min));
    let mut count = std::collections::BTreeMap::<[i32; 3], u32>::new();
    for p in &points {
        *count.entry([0, 1, 2].map(|k| (p[k] - min[k] + 0.05).floor() as i32)).or_default() += 1;
    }
    let cells = normalised(count.into_iter().filter(|&(_, n)| n > 500).map(|(c, _)| c));
    (cells, h.x_mirror, stderr)
}

const CONFIG: &str = r#"
[profiles.tiny]
base = "saturn3-ultra"
resolution_px = [120, 100]
display_mm = [12.0, 10.0]

[profiles.tiny-narrow]
base = "saturn3-ultra"
resolution_px = [100, 120]
display_mm = [10.0, 12.0]

[profiles.tiny-unmirrored]
base = "saturn3-ultra"
resolution_px = [120, 100]
display_mm = [12.0, 10.0]
mirror_x = false
"#;

#[test]
fn the_f_block_prints_as_the_model_not_its_mirror() {
    let model = f_block();
    // The F is chiral: no turn of its mirror image is the F (else this test could not fail).
    for q in 0..4 {
        assert_ne!(moved(&model, q, true), normalised(model.iter().copied()), "the test part is achiral");
    }
    let dir = tempfile::tempdir().unwrap();
    for printer in ["tiny", "tiny-narrow"] {
        let (cells, x_mirror, stderr) = printed(dir.path(), CONFIG, printer);
        assert!(x_mirror, "{printer}: the .goo must say its images are mirrored in x");
        assert_eq!(
            cells.len(),
            model.len(),
            "{printer}: printed {} cells, the model has {}",
            cells.len(),
            model.len()
        );
        let proper = (0..4).find(|&q| moved(&model, q, false) == cells);
        assert!(proper.is_some(), "{printer}: the print is not the model turned about z");
        assert!((0..4).all(|q| moved(&model, q, true) != cells), "{printer}: the print is mirrored");
        // The narrow plate only takes the 11 mm side along its 12 mm y: the part was turned.
        assert_eq!(stderr.contains("turned 90°"), printer == "tiny-narrow", "{printer}: {stderr}");
    }
    // Without the mirror the same panel prints the F mirrored, as this project's slicer did before.
    let (cells, x_mirror, _) = printed(dir.path(), CONFIG, "tiny-unmirrored");
    assert!(!x_mirror);
    assert!((0..4).any(|q| moved(&model, q, true) == cells), "an unmirrored image must print mirrored");
}
