//! `lampshade surface` and `lampshade generate` run as the real binary: bad inputs give a clear
//! error naming the file, a non-zero exit and no panic, and leave the inputs untouched.

use lampshade::mesh::{io, shapes, TriMesh};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::{lampshade, run};

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets").join(name)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Run `generate` on `surface` and `image`, expect a failure whose message contains every one of
/// `needles`, and check that no input changed and no output appeared.
fn expect_failure(dir: &Path, surface: &Path, image: &Path, needles: &[&str]) {
    let before: Vec<Vec<u8>> = [surface, image].iter().map(|p| std::fs::read(p).unwrap()).collect();
    let out = dir.join("lampshade-out.stl");
    let o = run(&[
        "generate".as_ref(),
        "--surface".as_ref(),
        surface.as_os_str(),
        "--image".as_ref(),
        image.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--spacing".as_ref(),
        "3".as_ref(),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success(), "expected failure, got success; stderr: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}: {err}");
    }
    let after: Vec<Vec<u8>> = [surface, image].iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(before == after, "an input file changed");
    assert!(!out.exists(), "an output was written despite the error");
}

fn good_surface(dir: &Path) -> PathBuf {
    let p = dir.join("shade.stl");
    io::write_stl(&p, &shapes::cylinder(30.0, 40.0, 48, 8)).unwrap();
    p
}

/// A cylinder with its bottom (and, if `both`, its top) closed by a fan around a centre vertex.
fn capped_cylinder(both: bool) -> TriMesh {
    let n = 24;
    let mut m = shapes::cylinder(30.0, 40.0, n, 4);
    let rows = 5;
    let bottom = m.positions.len() as u32;
    m.positions.push([0.0, 0.0, 0.0]);
    for j in 0..n {
        // The cap faces point down (away from the solid), opposite the band's bottom edge use.
        m.triangles.push([bottom, ((j + 1) % n) as u32, j as u32]);
    }
    if both {
        let top = m.positions.len() as u32;
        m.positions.push([0.0, 40.0, 0.0]);
        let base = ((rows - 1) * n) as u32;
        for j in 0..n {
            m.triangles.push([top, base + j as u32, base + ((j + 1) % n) as u32]);
        }
    }
    m
}

#[test]
fn truncated_stl_is_refused_with_counts() {
    let d = tempfile::tempdir().unwrap();
    let s = good_surface(d.path());
    let bytes = std::fs::read(&s).unwrap();
    let t = d.path().join("cut.stl");
    std::fs::write(&t, &bytes[..bytes.len() - 70]).unwrap();
    let n = (bytes.len() - 84) / 50;
    let needle = format!("truncated: header says {n} triangles, file holds {}", n - 2);
    expect_failure(d.path(), &t, &asset("coffee.jpg"), &["cut.stl", &needle]);
}

#[test]
fn nan_coordinates_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let s = good_surface(d.path());
    let mut bytes = std::fs::read(&s).unwrap();
    let at = 84 + 50 * 10 + 16;
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let p = d.path().join("nan.stl");
    std::fs::write(&p, &bytes).unwrap();
    expect_failure(d.path(), &p, &asset("coffee.jpg"), &["nan.stl", "non-finite", "triangle 10"]);
}

#[test]
fn empty_files_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let empty = d.path().join("empty.stl");
    std::fs::write(&empty, b"").unwrap();
    expect_failure(d.path(), &empty, &asset("coffee.jpg"), &["empty.stl", "empty file"]);
    let s = good_surface(d.path());
    let empty_img = d.path().join("empty.png");
    std::fs::write(&empty_img, b"").unwrap();
    expect_failure(d.path(), &s, &empty_img, &["empty.png", "not an image"]);
}

#[test]
fn text_file_named_jpg_is_not_an_image() {
    let d = tempfile::tempdir().unwrap();
    let s = good_surface(d.path());
    let img = d.path().join("photo.jpg");
    std::fs::write(&img, "Dear printer, please print my photo.\n").unwrap();
    expect_failure(d.path(), &s, &img, &["photo.jpg", "not an image"]);
}

/// A PNG whose header claims `w` × `h` grey pixels, with a tiny IDAT: a few bytes on disk.
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut crc = crc32fast::Hasher::new();
        crc.update(kind);
        crc.update(data);
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc.finalize().to_be_bytes());
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(&mut out, b"IEND", &[]);
    out
}

#[test]
fn huge_png_is_refused_from_its_header() {
    let d = tempfile::tempdir().unwrap();
    let s = good_surface(d.path());
    let img = d.path().join("huge.png");
    std::fs::write(&img, png_header_only(40_000, 40_000)).unwrap();
    let t = std::time::Instant::now();
    expect_failure(d.path(), &s, &img, &["huge.png", "40000 × 40000", "limit"]);
    // Decoding 1.6 G pixels would take far longer (and ~1.6 GB); the header alone is instant.
    assert!(t.elapsed().as_secs() < 10);
}

#[test]
fn closed_mesh_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("closed.stl");
    io::write_stl(&p, &capped_cylinder(true)).unwrap();
    expect_failure(d.path(), &p, &asset("coffee.jpg"), &["closed.stl", "no boundary loop"]);
}

#[test]
fn one_boundary_loop_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("cup.stl");
    io::write_stl(&p, &capped_cylinder(false)).unwrap();
    expect_failure(d.path(), &p, &asset("coffee.jpg"), &["cup.stl: ", "1 boundary loop found"]);
}

#[test]
fn non_manifold_edge_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let mut m = shapes::cylinder(30.0, 40.0, 24, 4);
    // A fin on a quad's diagonal (interior), oriented like the face across it: three faces there.
    let [a, b, _] = m.triangles[31];
    let fin = m.positions.len() as u32;
    let (pa, pb) = (m.positions[a as usize], m.positions[b as usize]);
    m.positions.push([(pa[0] + pb[0]) * 0.7, (pa[1] + pb[1]) * 0.5 + 3.0, (pa[2] + pb[2]) * 0.7]);
    m.triangles.push([b, a, fin]);
    let p = d.path().join("fin.obj");
    let mut s = String::new();
    for q in &m.positions {
        s.push_str(&format!("v {} {} {}\n", q[0], q[1], q[2]));
    }
    for t in &m.triangles {
        s.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    std::fs::write(&p, s).unwrap();
    expect_failure(d.path(), &p, &asset("coffee.jpg"), &["fin.obj", "more than two triangles"]);
}

#[test]
fn bad_settings_are_refused_before_reading() {
    let d = tempfile::tempdir().unwrap();
    let s = good_surface(d.path());
    let out = d.path().join("o.stl");
    let base = |extra: &[&str]| {
        let mut a: Vec<std::ffi::OsString> = vec![
            "generate".into(),
            "--surface".into(),
            s.clone().into(),
            "--image".into(),
            asset("coffee.jpg").into(),
            "--out".into(),
            out.clone().into(),
        ];
        a.extend(extra.iter().map(|x| x.into()));
        lampshade().args(a).output().unwrap()
    };
    for (extra, needle) in [
        (&["--tmin", "3", "--tmax", "2"][..], "--tmin"),
        (&["--curve", "beer-lambert"][..], "--transmission-per-mm"),
        (&["--curve", "beer-lambert", "--transmission-per-mm", "1.5"][..], "between 0 and 1"),
        (&["--spacing=-1"][..], "--spacing"),
        (&["--spacing", "0"][..], "--spacing"),
    ] {
        let o = base(extra);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(needle) && !e.contains("panicked"), "{extra:?}: {e}");
    }
    // The output may not overwrite an input.
    let o = lampshade()
        .args(["generate", "--surface"])
        .arg(&s)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(&s)
        .output()
        .unwrap();
    assert!(!o.status.success() && stderr(&o).contains("refusing to overwrite"), "{}", stderr(&o));
    assert_eq!(io::read_mesh(&s).unwrap().face_count(), 48 * 8 * 2);
}

#[test]
fn surface_writes_each_shape_and_the_z_axis_variant() {
    let d = tempfile::tempdir().unwrap();
    for shape in ["cylinder", "cone", "sphere", "vase", "freeform"] {
        let p = d.path().join(format!("{shape}.stl"));
        let o = lampshade()
            .args([
                "surface",
                "--shape",
                shape,
                "--radius",
                "40",
                "--height",
                "60",
                "--segments",
                "32",
                "--rows",
                "6",
            ])
            .arg("--out")
            .arg(&p)
            .output()
            .unwrap();
        assert!(o.status.success(), "{shape}: {}", stderr(&o));
        let m = io::read_mesh(&p).unwrap();
        assert_eq!(m.face_count(), 32 * 6 * 2, "{shape}");
        let (lo, hi) = m.bounds().unwrap();
        assert!((hi[1] - lo[1] - 60.0).abs() < 1e-3, "{shape}: height along y {}", hi[1] - lo[1]);
    }
    let p = d.path().join("profile.stl");
    let o = lampshade()
        .args([
            "surface",
            "--shape",
            "profile",
            "--profile",
            "40,0;55,50;30,100",
            "--axis",
            "z",
            "--rows",
            "4",
        ])
        .arg("--out")
        .arg(&p)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let (lo, hi) = io::read_mesh(&p).unwrap().bounds().unwrap();
    assert!((hi[2] - lo[2] - 100.0).abs() < 1e-3 && lo[2].abs() < 1e-3, "axis z: {lo:?} {hi:?}");
    // A bad profile is an error, not a panic.
    let o = lampshade()
        .args(["surface", "--shape", "profile", "--profile", "40,0"])
        .arg("--out")
        .arg(&p)
        .output()
        .unwrap();
    assert!(!o.status.success() && stderr(&o).contains("two") && !stderr(&o).contains("panicked"));
}

/// Each undirected edge with the directions it is used in.
fn edge_uses(m: &TriMesh) -> HashMap<[u32; 2], (u32, u32)> {
    let mut map = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let e = map.entry([a.min(b), a.max(b)]).or_insert((0, 0));
            if a < b {
                e.0 += 1;
            } else {
                e.1 += 1;
            }
        }
    }
    map
}

#[test]
fn surface_then_generate_makes_a_closed_lampshade() {
    let d = tempfile::tempdir().unwrap();
    let shade = d.path().join("shade.stl");
    let o = lampshade()
        .args([
            "surface",
            "--shape",
            "cylinder",
            "--radius",
            "30",
            "--height",
            "45",
            "--segments",
            "24",
            "--rows",
            "1",
        ])
        .arg("--out")
        .arg(&shade)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = d.path().join("lampshade.stl");
    let report = d.path().join("report.json");
    let o = lampshade()
        .arg("generate")
        .arg("--surface")
        .arg(&shade)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(&out)
        .args(["--spacing", "1.5"])
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let m = io::read_mesh(&out).unwrap();
    // Closed and consistently oriented: every edge used once in each direction.
    for (e, uses) in edge_uses(&m) {
        assert_eq!(uses, (1, 1), "edge {e:?}");
    }
    assert!(m.signed_volume() > 0.0);
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["surface"].as_str().unwrap(), shade.to_str().unwrap());
    assert_eq!(json["faces_out"].as_u64().unwrap() as usize, m.face_count());
    assert_eq!(json["faces_in"].as_u64().unwrap(), 48);
    // Measured, not left at a default: every timed step takes some time, and none took minutes.
    for key in ["write_seconds", "read_surface_seconds"] {
        let t = json[key].as_f64().unwrap();
        assert!(t > 0.0 && t < 60.0, "{key} = {t}");
    }
    let stages: Vec<&str> =
        json["stage_seconds"].as_array().unwrap().iter().map(|s| s["stage"].as_str().unwrap()).collect();
    assert!(stages.contains(&"flatten") && stages.contains(&"shell"), "{stages:?}");
}

#[test]
fn coarse_cad_surface_is_refined_to_the_spacing() {
    let d = tempfile::tempdir().unwrap();
    // 48 slivers, 3.9 mm wide and 45 mm tall, like a coarse CAD export.
    let shade = d.path().join("cad.stl");
    io::write_stl(&shade, &shapes::cylinder(30.0, 45.0, 24, 1)).unwrap();
    let out = d.path().join("lampshade.stl");
    let o = lampshade()
        .arg("generate")
        .arg("--surface")
        .arg(&shade)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(&out)
        .args(["--spacing", "1.5"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let m = io::read_mesh(&out).unwrap();
    // Inner and outer wall each cover 2π·30 × 45 mm² at ≤ 1.5 mm spacing: thousands of faces.
    let per_wall = (2.0 * std::f64::consts::PI * 30.0 * 45.0) / (1.5 * 1.5);
    assert!(m.face_count() as f64 > 2.0 * per_wall, "{} faces: the surface was not refined", m.face_count());
}

#[test]
fn preview_sheet_and_score_come_with_generate() {
    let d = tempfile::tempdir().unwrap();
    let shade = good_surface(d.path());
    let out = d.path().join("lampshade.stl");
    let report = d.path().join("report.json");
    let preview = d.path().join("preview.png");
    let o = lampshade()
        .arg("generate")
        .arg("--surface")
        .arg(&shade)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(&out)
        .args(["--spacing", "0.8"])
        .arg("--report")
        .arg(&report)
        .arg("--preview")
        .arg(&preview)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(&preview).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (lampshade::preview::SHEET_WIDTH, lampshade::preview::SHEET_HEIGHT)
    );
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let ssim = json["fidelity"]["ssim"].as_f64().expect("report carries the score");
    // A shell made from this very photo must reproduce it well.
    assert!(ssim > 0.8, "ssim {ssim}");
    assert!(stderr(&o).contains("ssim "), "{}", stderr(&o));
}

#[test]
fn conformal_flattening_is_chosen_reported_and_keeps_angles_on_a_vase() {
    let d = tempfile::tempdir().unwrap();
    let shade = d.path().join("vase.stl");
    let o = lampshade()
        .args(["surface", "--shape", "vase", "--radius", "40", "--height", "100", "--segments", "96"])
        .args(["--rows", "30", "--out"])
        .arg(&shade)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let sigma = |flatten: &str| {
        let (out, report) =
            (d.path().join(format!("{flatten}.stl")), d.path().join(format!("{flatten}.json")));
        let o = lampshade()
            .arg("generate")
            .arg("--surface")
            .arg(&shade)
            .arg("--image")
            .arg(asset("coffee.jpg"))
            .arg("--out")
            .arg(&out)
            .args(["--spacing", "1.5", "--flatten", flatten, "--report"])
            .arg(&report)
            .output()
            .unwrap();
        assert!(o.status.success(), "{flatten}: {}", stderr(&o));
        for (e, uses) in edge_uses(&io::read_mesh(&out).unwrap()) {
            assert_eq!(uses, (1, 1), "{flatten}: edge {e:?}");
        }
        let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        assert_eq!(json["flattening"], flatten);
        json["distortion"]["sigma_ratio"]["median"].as_f64().unwrap()
    };
    let (paper, conformal) = (sigma("paper"), sigma("conformal"));
    assert!(
        conformal < 1.05 && conformal - 1.0 < (paper - 1.0) / 3.0,
        "σ1/σ2 paper {paper}, conformal {conformal}"
    );
    let o = lampshade().args(["generate", "--flatten", "sideways"]).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("sideways"), "{}", stderr(&o));
}

/// Issue 14 end to end: a CAD shade standing on z gets an E27 fitting on its top rim, the report says
/// so, and `slice --plate-rim top` prints the spider first, flat on the plate.
#[test]
fn a_fitting_is_generated_reported_and_printed_first() {
    let d = tempfile::tempdir().unwrap();
    let shade = d.path().join("drum.stl");
    let o = lampshade()
        .args(["surface", "--shape", "cylinder", "--radius", "40", "--height", "30", "--segments", "96"])
        .args(["--rows", "6", "--axis", "z", "--out"])
        .arg(&shade)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let (out, report) = (d.path().join("lamp.stl"), d.path().join("lamp.json"));
    let o = lampshade()
        .args(["generate", "--surface"])
        .arg(&shade)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(&out)
        .args(["--spacing", "1.0", "--fitting", "e27", "--spokes", "4", "--negative", "--report"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    for (e, uses) in edge_uses(&io::read_mesh(&out).unwrap()) {
        assert_eq!(uses, (1, 1), "edge {e:?}");
    }
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["fitting"]["genus"], 5);
    assert_eq!(json["fitting"]["spec"]["socket"], "e27");
    assert_eq!(json["plate_rim"], "top");
    assert_eq!(json["image_controls"]["negative"], true);
    assert_eq!(json["euler_characteristic"], -8);

    let sliced = |rim: &str| {
        let (goo, rep) = (d.path().join(format!("{rim}.goo")), d.path().join(format!("{rim}.json")));
        let o = lampshade()
            .args(["slice", "--printer", "generic-4k", "--layer-height", "0.2", "--plate-rim", rim, "--mesh"])
            .arg(&out)
            .arg("--out")
            .arg(&goo)
            .arg("--report")
            .arg(&rep)
            .output()
            .unwrap();
        assert!(o.status.success(), "{rim}: {}", stderr(&o));
        let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&rep).unwrap()).unwrap();
        json["lit_area_mm2"].as_array().unwrap().iter().map(|a| a.as_f64().unwrap()).collect::<Vec<f64>>()
    };
    let (top, bottom) = (sliced("top"), sliced("bottom"));
    // One thumbnail path: the `.goo` previews are `preview`'s render of the shade standing as a lamp
    // (not turned over), the same picture the daemon writes.
    let mut upright = io::read_mesh(&out).unwrap();
    lampshade::slice::upright::stand_upright(&mut upright);
    let sizes = lampshade::slice::format::Format::Goo.preview_sizes();
    let want =
        lampshade::farm::pipeline::file_thumbnails(&upright, &lampshade::preview::Optics::default(), sizes);
    // What a .goo stores of them: RGB565, read back widened to 8 bits a channel.
    let stored = |img: &image::RgbImage| -> Vec<u16> {
        img.pixels().map(|p| lampshade::slice::format::goo::job::rgb565(p.0)).collect()
    };
    for rim in ["top", "bottom"] {
        let mut r = lampshade::slice::format::open(&d.path().join(format!("{rim}.goo"))).unwrap();
        let got = r.previews().unwrap();
        assert_eq!(got.len(), 2, "{rim}");
        for (g, w) in got.iter().zip(&want) {
            assert!(g.dimensions() == w.dimensions() && stored(g) == stored(w), "{rim}: other previews");
        }
    }
    // The spider (ring, four spokes, the rim's wall) is far larger than the wall's section; stood the
    // other way it is the last layers instead.
    let wall = top[top.len() / 2];
    assert!(top[0] > 2.0 * wall, "layer 0 {:.0} mm², the wall {wall:.0} mm²", top[0]);
    assert!(bottom[0] < 1.5 * wall && *bottom.last().unwrap() > 0.9 * top[0]);
    let o = lampshade()
        .args(["generate", "--surface"])
        .arg(&shade)
        .arg("--image")
        .arg(asset("coffee.jpg"))
        .arg("--out")
        .arg(d.path().join("never.stl"))
        .args(["--fitting", "e26"])
        .output()
        .unwrap();
    assert!(!o.status.success() && stderr(&o).contains("e26"), "{}", stderr(&o));
    assert!(!d.path().join("never.stl").exists());
}

/// The shapes people buy, from `lampshade surface`: open bands with two rims; bad counts refused.
#[test]
fn surface_makes_drums_bells_and_panelled_prisms() {
    let d = tempfile::tempdir().unwrap();
    for args in [
        &["--shape", "drum", "--radius", "60", "--ring-width", "15"][..],
        &["--shape", "bell", "--radius", "55"][..],
        &["--shape", "prism", "--sides", "8", "--axis", "z"][..],
    ] {
        let out = d.path().join(format!("{}.stl", args[1]));
        let o = lampshade().arg("surface").args(args).arg("--out").arg(&out).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        let m = io::read_mesh(&out).unwrap();
        assert!(lampshade::mesh::topology::check_lampshade(&m).is_ok(), "{args:?} is not an open band");
    }
    for (args, needle) in [
        (&["--shape", "prism", "--sides", "4"][..], "--sides"),
        (&["--shape", "prism", "--sides", "13"][..], "--sides"),
        (&["--shape", "drum", "--radius", "30", "--ring-width", "30"][..], "--ring-width"),
    ] {
        let o =
            lampshade().arg("surface").args(args).arg("--out").arg(d.path().join("x.stl")).output().unwrap();
        assert!(!o.status.success() && stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn a_groove_tighter_than_the_wall_is_refused_saying_where() {
    // A V-groove 1.5 mm deep and 3 mm wide at 30–33 mm up a cylinder, walls up to 2.4 mm: with the
    // wall kept along the normal the groove's outer wall folds whatever the offset direction.
    let d = tempfile::tempdir().unwrap();
    let s = d.path().join("grooved.stl");
    let profile = [(40.0, 0.0), (40.0, 30.0), (38.5, 31.5), (40.0, 33.0), (40.0, 60.0)];
    io::write_stl(&s, &shapes::revolve(&profile, 120, 8)).unwrap();
    let image = asset("coffee.jpg");
    let before: Vec<Vec<u8>> = [&s, &image].iter().map(|p| std::fs::read(p).unwrap()).collect();
    let out = d.path().join("out.stl");
    let o = lampshade()
        .args(["generate", "--spacing", "0.5", "--tmin", "2.4", "--tmax", "2.5", "--surface"])
        .arg(&s)
        .arg("--image")
        .arg(&image)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = stderr(&o);
    assert!(!o.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("grooved.stl") && err.contains("misses its mapped thickness"), "{err}");
    assert!(err.contains("crease or groove"), "says why: {err}");
    // Where: the flat map's height runs along the profile, so the groove is 30–32.2 mm up.
    let up: f64 = err
        .split(" mm up from the bottom rim")
        .next()
        .and_then(|h| h.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no height in {err}"));
    assert!((29.0..=33.5).contains(&up), "worst {up} mm up, not at the groove: {err}");
    let after: Vec<Vec<u8>> = [&s, &image].iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(before == after && !out.exists());
}
