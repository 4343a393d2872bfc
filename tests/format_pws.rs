//! Photon Workshop files: PrusaSlicer 2.9's `.pwmx` / `.pwmo` / `.pwms` read and compared with this
//! project's own slicing of the same model; every written version round-tripped through the reader;
//! cut and corrupted files refused with an error naming the file and where.

use lampshade::job::PrintLayer;
use lampshade::slice::format::goo::job::rgb565;
use lampshade::slice::format::pws::{machine, PwsReader};
use lampshade::slice::format::{self, mask_runs, FileFormat, Format, JobHeader};
use lampshade::slice::profile::{Material, PrinterProfile, Profiles};
use lampshade::slice::{job_header, slice_mesh, slice_to_file, SliceOptions, SliceSummary};
use std::path::{Path, PathBuf};

#[path = "common/solids.rs"]
mod solids;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pws").join(name)
}

/// The `key = value` lines of one of the sample's `.ini` files.
fn ini(name: &str) -> std::collections::HashMap<String, String> {
    std::fs::read_to_string(data(name))
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once('=').map(|(k, v)| (k.trim().to_string(), v.trim().to_string())))
        .collect()
}

/// Sum of grey / 255 over a mask, in pixels.
fn lit_pixels(mask: &[u8]) -> f64 {
    mask_runs(mask).unwrap().iter().map(|&(g, n)| g as f64 / 255.0 * n as f64).sum()
}

/// Grey-weighted centroid of a mask (x, y in pixels).
fn centroid(mask: &[u8], width: u32) -> [f64; 2] {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    let mut at = 0u64;
    for (g, n) in mask_runs(mask).unwrap() {
        if g > 0 {
            // Split the run at row ends so each piece has one row.
            let (mut p, end) = (at, at + n as u64);
            while p < end {
                let row_end = (p / width as u64 + 1) * width as u64;
                let q = end.min(row_end);
                let w = g as f64 / 255.0 * (q - p) as f64;
                let (x0, x1) = ((p % width as u64) as f64, ((q - 1) % width as u64) as f64 + 1.0);
                s += w;
                sx += w * (x0 + x1) / 2.0;
                sy += w * ((p / width as u64) as f64 + 0.5);
                p = q;
            }
        }
        at += n as u64;
    }
    [sx / s, sy / s]
}

/// The sample's printer: display, pixels and mirroring from its `.ini`.
fn sample_printer(conf: &std::collections::HashMap<String, String>, f: Format) -> PrinterProfile {
    let num = |k: &str| conf[k].parse::<f64>().unwrap();
    PrinterProfile {
        name: machine(f).unwrap().name.into(),
        resolution_px: [num("display_pixels_x") as u32, num("display_pixels_y") as u32],
        display_mm: [num("display_width"), num("display_height")],
        z_max_mm: num("max_print_height"),
        mirror_x: conf["display_mirror_x"] == "1",
        mirror_y: conf["display_mirror_y"] == "1",
        format: f,
        format_version: None,
    }
}

/// PrusaSlicer's files against this project's slicing of the same `model.stl` on the same printer.
///
/// PrusaSlicer stands the STL on its +z axis; the project prints along the mesh's +y (its
/// `slice::upright::stand_upright` turns a CAD part standing on +z by (x, y, z) → (x, z, −y), and
/// `slice_mesh` then puts mesh (x, −z, y) on the plate: the STL's own x, y, z again), centred on the
/// plate, mirrored in x as the `.ini` says. The model is not a shade with a clear hole axis, so the
/// turn is applied here directly rather than left to `stand_upright`'s guess. What is compared:
/// the layer count and each layer's lit area (sum of grey / 255 × pixel area) within 0.5 % (on the
/// cone's last layers, under 0.5 mm², within 4 pixels' worth instead: measured 1.7 px at most). The
/// areas do not depend on placement, and the placements differ: PrusaSlicer puts the part off the
/// display's centre (36 × 26 mm away on the `.pwmx`), the project centres it. So the placement is
/// checked relatively: each layer's lit centroid is the same offset from ours as layer 0's, within
/// two pixels — which holds only if both slicers turn and mirror the part alike, as the box, the
/// cone and the cylinder end at different heights and move the centroid.
#[test]
fn prusaslicer_files_read_and_match_the_projects_own_slicing() {
    let mut mesh = lampshade::mesh::io::read_mesh(&data("model.stl")).unwrap();
    for p in &mut mesh.positions {
        *p = [p[0], p[2], -p[1]];
    }
    for (file, f) in [
        ("ps29_model.pwmx", Format::Pwmx),
        ("ps29_model.pwmo", Format::Pwmo),
        ("ps29_model.pwms", Format::Pwms),
    ] {
        let conf = ini(&format!("{file}.ini"));
        let num = |k: &str| conf[k].parse::<f32>().unwrap();
        let printer = sample_printer(&conf, f);
        let material = Material {
            layer_height_mm: num("layer_height") as f64,
            exposure_s: num("exposure_time") as f64,
            bottom_exposure_s: num("initial_exposure_time") as f64,
            // PrusaSlicer's Anycubic export takes `faded_layers` as the bottom layer count.
            bottom_layers: num("faded_layers") as u32,
            transition_layers: 0,
            ..Profiles::builtin().material("standard").unwrap().clone()
        };
        let mut ours = Vec::new();
        let summary =
            slice_mesh(&mesh, &printer, &material, &SliceOptions { layer_height_mm: None, aa: 16 }, |l| {
                ours.push(l);
                Ok(())
            })
            .unwrap();

        let path = data(file);
        let mut r = format::open(&path).unwrap();
        let h = r.header().clone();
        assert_eq!(h.format, FileFormat { format: f, version: 1 }, "{file}");
        assert_eq!(h.resolution_px, printer.resolution_px, "{file}");
        assert_eq!(h.layer_height_mm, num("layer_height"), "{file}");
        assert_eq!(h.settings.exposure_s, num("exposure_time"), "{file}");
        assert_eq!(h.settings.bottom_exposure_s, num("initial_exposure_time"), "{file}");
        assert_eq!(h.settings.bottom_layers, num("faded_layers") as u32, "{file}");
        assert_eq!(h.layers, summary.layers, "{file}");
        assert_eq!(r.layer_count(), 140, "{file}: a 7 mm part in 0.05 mm layers");
        // Version 1 names no machine and gives a 50 µm pixel whatever the model: the reader takes
        // the model's own panel (the `.ini`'s) since the resolution is its own.
        assert_eq!(h.display_mm, [num("display_width"), num("display_height")], "{file}");
        assert_eq!(h.printer_name, machine(f).unwrap().name, "{file}");

        let [px, py] = printer.pitch_mm();
        let spans = r.layer_spans();
        let file_len = std::fs::metadata(&path).unwrap().len();
        assert_eq!(spans.last().unwrap().end, file_len, "{file}: the last layer ends the file");
        let mut worst = (0.0f64, 0);
        let mut worst_shift = 0.0f64;
        let mut offset: Option<[f64; 2]> = None;
        let mut tip_layers = 0;
        for (i, mine) in ours.iter().enumerate() {
            let l = r.layer(i as u32).unwrap();
            assert_eq!(l.index, i as u32);
            let theirs = lit_pixels(&l.mask) * px * py;
            let rel = (theirs - mine.lit_area_mm2).abs() / mine.lit_area_mm2;
            if rel > worst.0 {
                worst = (rel, i);
            }
            if rel >= 0.005 {
                // Only the cone's last layers, a few hundred pixels or less.
                assert!(mine.lit_area_mm2 < 0.5, "{file} layer {i}: {:.2} % apart", rel * 100.0);
                tip_layers += 1;
            }
            // 0.5 %, except where a section is so small (the cone's tip) that 0.5 % is less than
            // a pixel's worth: there the areas agree within 4 pixels.
            let tolerance = (0.005 * mine.lit_area_mm2).max(4.0 * px * py);
            assert!(
                (theirs - mine.lit_area_mm2).abs() < tolerance,
                "{file} layer {i}: PrusaSlicer {theirs:.4} mm², ours {:.4} mm²",
                mine.lit_area_mm2
            );
            let (a, b) = (
                centroid(&l.mask, printer.resolution_px[0]),
                centroid(&mine.layer.mask, printer.resolution_px[0]),
            );
            let d = [a[0] - b[0], a[1] - b[1]];
            let d0 = *offset.get_or_insert(d);
            let shift = ((d[0] - d0[0]).powi(2) + (d[1] - d0[1]).powi(2)).sqrt();
            worst_shift = worst_shift.max(shift);
            assert!(
                shift < 2.0,
                "{file} layer {i}: PrusaSlicer's section is at {a:?} px, ours at {b:?}: not the offset {d0:?} of layer 0"
            );
            let expected_exposure = if i < 3 { 30.0 } else { 6.0 };
            assert_eq!(l.exposure_s, expected_exposure, "{file} layer {i}");
            assert!((l.z_mm - (i + 1) as f32 * 0.05).abs() < 1e-4, "{file} layer {i}: z {}", l.z_mm);
        }
        eprintln!(
            "{file}: {} layers, worst lit-area difference {:.3} % (layer {}), {tip_layers} tip layers past 0.5 %; PrusaSlicer's part sits {:?} px from ours, \
             the same in every layer within {worst_shift:.2} px",
            ours.len(),
            worst.0 * 100.0,
            worst.1,
            offset.unwrap()
        );
        let previews = r.previews().unwrap();
        assert_eq!(previews.len(), 1, "{file}");
        assert_eq!(previews[0].dimensions(), (224, 168), "{file}");
    }
}

/// A printer with `f`'s own panel (the project's facts table), mirrored in x as Anycubic's are.
fn anycubic(f: Format, version: u32) -> PrinterProfile {
    let m = machine(f).unwrap();
    PrinterProfile {
        name: m.name.into(),
        resolution_px: m.resolution_px,
        display_mm: [m.display_mm[0] as f64, m.display_mm[1] as f64],
        z_max_mm: m.z_max_mm as f64,
        mirror_x: true,
        mirror_y: false,
        format: f,
        format_version: Some(version),
    }
}

/// The ring sliced into `path` in `printer`'s format: the summary and every layer as the slicer made it.
fn slice_ring(printer: &PrinterProfile, path: &Path) -> (SliceSummary, Vec<PrintLayer>, Material) {
    let material = Profiles::builtin().material("standard").unwrap().clone();
    let mesh = solids::closed_ring(6.0, 1.5, 1.0, 256);
    let mut layers = Vec::new();
    let preview = image::RgbImage::from_fn(224, 168, |x, y| image::Rgb([x as u8, y as u8, 200]));
    let summary = slice_to_file(
        &mesh,
        printer,
        "standard",
        &material,
        &SliceOptions { layer_height_mm: Some(0.05), aa: 16 },
        |sizes| {
            assert_eq!(sizes, &[(224, 168)]);
            vec![preview]
        },
        path,
        |l| {
            layers.push(l.layer.clone());
            Ok(())
        },
    )
    .unwrap();
    (summary, layers, material)
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-5 * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn every_written_version_reads_back_exactly_what_was_sliced_quantised_to_16_levels() {
    let dir = tempfile::tempdir().unwrap();
    for (f, v) in [
        (Format::Pwmx, 1),
        (Format::Pwmo, 1),
        (Format::Pwms, 516),
        (Format::Pwma, 515),
        (Format::Pwmb, 517),
        (Format::Pm3n, 517),
        (Format::Pm5s, 518),
    ] {
        let printer = anycubic(f, v);
        let path = dir.path().join(format!("ring.{}", f.extension()));
        let (summary, sliced, material) = slice_ring(&printer, &path);
        assert!(!path.with_extension(format!("{}.part", f.extension())).exists());
        let want: JobHeader = job_header(&printer, "standard", &material, 0.05, 16, Some(&summary));
        let mut r = format::open(&path).unwrap();
        let h = r.header().clone();
        let what = format!("{f} v{v}");
        assert_eq!(h.format, FileFormat { format: f, version: v }, "{what}");
        assert_eq!(h.printer_name, want.printer_name, "{what}");
        // Not stored by the format: the material's name, the panel's mirroring (always x).
        assert_eq!(h.material_name, "", "{what}");
        assert_eq!((h.mirror_x, h.mirror_y), (true, false), "{what}");
        assert_eq!(h.resolution_px, want.resolution_px, "{what}");
        assert_eq!(h.display_mm, want.display_mm, "{what}");
        assert_eq!(h.z_max_mm, want.z_max_mm, "{what}");
        assert_eq!(h.layer_height_mm, want.layer_height_mm, "{what}");
        assert_eq!(h.layers, 20, "{what}");
        assert_eq!(h.layers, want.layers, "{what}");
        assert_eq!(h.aa, 16, "{what}");
        let (s, w) = (&h.settings, &want.settings);
        assert_eq!(
            (s.bottom_layers, s.transition_layers, s.exposure_s, s.bottom_exposure_s),
            (w.bottom_layers, w.transition_layers, w.exposure_s, w.bottom_exposure_s),
            "{what}"
        );
        assert_eq!(
            (s.lift_mm, s.bottom_lift_mm, s.light_off_s),
            (w.lift_mm, w.bottom_lift_mm, w.light_off_s),
            "{what}"
        );
        // One light-off delay, no light power: the bottom layers' delay reads as the normal one.
        assert_eq!((s.bottom_light_off_s, s.pwm, s.bottom_pwm), (w.light_off_s, 255, 255), "{what}");
        // Speeds are stored in mm/s: equal up to that conversion's rounding.
        assert!(close(s.lift_speed_mm_min, w.lift_speed_mm_min), "{what}: {s:?}");
        assert!(close(s.bottom_lift_speed_mm_min, w.bottom_lift_speed_mm_min), "{what}: {s:?}");
        assert!(close(s.retract_speed_mm_min, w.retract_speed_mm_min), "{what}: {s:?}");
        // Before 516 there is no bottom retract speed (no EXTRA section).
        let bottom_retract = if v >= 516 { w.bottom_retract_speed_mm_min } else { w.retract_speed_mm_min };
        assert!(close(s.bottom_retract_speed_mm_min, bottom_retract), "{what}: {s:?}");
        assert_eq!(h.print_time_s, want.print_time_s.round(), "{what}");
        assert!(close(h.volume_mm3, want.volume_mm3) && h.volume_mm3 > 0.0, "{what}");
        assert_eq!((h.weight_g, h.price), (want.weight_g, want.price), "{what}");

        assert_eq!(r.layer_count(), sliced.len() as u32, "{what}");
        let spans = r.layer_spans();
        assert_eq!(spans.last().unwrap().end, std::fs::metadata(&path).unwrap().len(), "{what}");
        for (i, orig) in sliced.iter().enumerate() {
            let idx = i as u32;
            assert_eq!(
                spans[i].start,
                if i == 0 { spans[0].start } else { spans[i - 1].end },
                "{what} layer {i}"
            );
            let got = r.layer(idx).unwrap();
            let settings = r.layer_settings(idx).unwrap();
            assert!(settings.mask.is_empty());
            assert_eq!(PrintLayer { mask: got.mask.clone(), ..settings.clone() }, got, "{what} layer {i}");
            let mut quantised: Vec<(u8, u32)> = Vec::new();
            for (g, n) in mask_runs(&orig.mask).unwrap() {
                let s = f.stored_grey(16, g);
                match quantised.last_mut() {
                    Some(last) if last.0 == s => last.1 += n,
                    _ => quantised.push((s, n)),
                }
            }
            assert_eq!(mask_runs(&got.mask).unwrap(), quantised, "{what} layer {i}: runs");
            assert!(quantised.iter().any(|&(g, _)| g > 0 && g < 255), "{what} layer {i}: grey edges kept");
            assert!((got.z_mm - orig.z_mm).abs() < 1e-4, "{what} layer {i}: z {} vs {}", got.z_mm, orig.z_mm);
            assert_eq!((got.exposure_s, got.lift_mm), (orig.exposure_s, orig.lift_mm), "{what} layer {i}");
            assert!(close(got.lift_speed_mm_min, orig.lift_speed_mm_min), "{what} layer {i}");
            let bottom = idx < material.bottom_layers;
            let retract = if bottom && v >= 516 {
                material.bottom_retract_speed_mm_min
            } else {
                material.retract_speed_mm_min
            };
            assert!(close(got.retract_speed_mm_min, retract as f32), "{what} layer {i}: {got:?}");
            assert_eq!(
                (got.light_off_delay_s, got.pwm),
                (material.light_off_delay_s as f32, 255),
                "{what} layer {i}"
            );
        }
        // The transition layers step their exposure between bottom and normal, layer by layer.
        assert!(sliced[5].exposure_s < sliced[4].exposure_s && sliced[8].exposure_s > sliced[9].exposure_s);
        let previews = r.previews().unwrap();
        assert_eq!(previews[0].dimensions(), (224, 168), "{what}");
        assert_eq!(rgb565(previews[0].get_pixel(100, 50).0), rgb565([100, 50, 200]), "{what}");
    }
}

fn written_pwmx(dir: &Path) -> PathBuf {
    let path = dir.join("ring.pwmx");
    slice_ring(&anycubic(Format::Pwmx, 1), &path);
    path
}

fn open_error(path: &Path) -> String {
    PwsReader::open(path, Some(Format::Pwmx)).err().expect("must be refused").to_string()
}

#[test]
fn a_cut_file_is_refused_naming_the_file_and_where() {
    let dir = tempfile::tempdir().unwrap();
    let path = written_pwmx(dir.path());
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.pwmx");
    std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
    let e = open_error(&cut);
    assert!(
        e.contains("cut.pwmx") && e.contains("layer 19's data") && e.contains("runs past the end"),
        "{e}"
    );
    // Cut inside the preview.
    std::fs::write(&cut, &bytes[..5000]).unwrap();
    let e = open_error(&cut);
    assert!(e.contains("cut.pwmx") && e.contains("PREVIEW") && e.contains("byte"), "{e}");
    // Cut inside the file mark.
    std::fs::write(&cut, &bytes[..20]).unwrap();
    let e = open_error(&cut);
    assert!(e.contains("cut.pwmx") && e.contains("file mark"), "{e}");
}

#[test]
fn corrupted_offsets_lengths_and_marks_are_refused_naming_where() {
    let dir = tempfile::tempdir().unwrap();
    let path = written_pwmx(dir.path());
    let good = std::fs::read(&path).unwrap();
    let u32_at = |b: &[u8], at: usize| u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize;
    let layer_def = u32_at(&good, 0x24);
    let entry = |i: usize| layer_def + 20 + 32 * i;
    let bad = dir.path().join("bad.pwmx");

    // Layer 3's data address past the end of the file.
    let mut b = good.clone();
    b[entry(3)..entry(3) + 4].copy_from_slice(&(good.len() as u32 - 4).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let e = open_error(&bad);
    assert!(
        e.contains("bad.pwmx") && e.contains("layer 3's data") && e.contains(&format!("byte {}", entry(3))),
        "{e}"
    );

    // The layer table's address past the end.
    let mut b = good.clone();
    b[0x24..0x28].copy_from_slice(&(good.len() as u32 + 100).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let e = open_error(&bad);
    assert!(e.contains("bad.pwmx") && e.contains("LAYERDEF") && e.contains("runs past the end"), "{e}");

    // Layer 5's data one byte short: it opens, but the layer does not decode to the display.
    let mut b = good.clone();
    let len = u32_at(&good, entry(5) + 4) as u32;
    b[entry(5) + 4..entry(5) + 8].copy_from_slice(&(len - 1).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let mut r = format::open(&bad).unwrap();
    let e = r.layer(5).expect_err("must fail").to_string();
    let at = u32_at(&good, entry(5));
    assert!(e.contains("bad.pwmx") && e.contains("layer 5") && e.contains(&format!("byte {at}")), "{e}");
    assert!(r.layer(4).is_ok() && r.layer(6).is_ok());

    // A bad file mark.
    let mut b = good.clone();
    b[3] = b'X';
    std::fs::write(&bad, &b).unwrap();
    let e = open_error(&bad);
    assert!(e.contains("bad.pwmx") && e.contains("no file mark"), "{e}");
    assert!(format::open(&bad).is_err());

    // An unknown version.
    let mut b = good.clone();
    b[12..16].copy_from_slice(&600u32.to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let e = open_error(&bad);
    assert!(e.contains("bad.pwmx") && e.contains("version 600"), "{e}");
}

#[test]
fn a_writer_refuses_what_the_format_cannot_say_and_a_wrong_layer_count() {
    let dir = tempfile::tempdir().unwrap();
    let material = Profiles::builtin().material("standard").unwrap().clone();
    let mut printer = anycubic(Format::Pwmx, 1);
    printer.mirror_x = false;
    let mut h = job_header(&printer, "standard", &material, 0.05, 16, None);
    h.layers = 2;
    let path = dir.path().join("x.pwmx");
    let e = format::create(&path, &h).err().expect("must be refused").to_string();
    assert!(e.contains("mirror"), "{e}");
    // Announced 2 layers, finished after none: no file appears.
    h.mirror_x = true;
    let w = format::create(&path, &h).unwrap();
    assert!(format::part_path(&path).exists());
    let e = w.finish(&h, &[]).expect_err("must fail").to_string();
    assert!(e.contains("x.pwmx") && e.contains("2 layers"), "{e}");
    assert!(!path.exists() && !format::part_path(&path).exists());
    // A version the format does not have.
    h.format = FileFormat { format: Format::Pm5s, version: 1 };
    assert!(format::create(&path, &h).is_err());
}
