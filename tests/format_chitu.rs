//! ChiTu `.ctb` (v3, v4), `.cbddlp` and `.photon`: Chitubox's own `stairs.ctb` read with the values
//! mariner's tests state; a sliced ring written and read back exactly (header, quantised masks,
//! layer settings, previews, byte spans); truncated and corrupted files refused naming where.

use image::RgbImage;
use lampshade::job::PrintLayer;
use lampshade::slice::format::chitu::{preview::stored_colour, ChituReader};
use lampshade::slice::format::{self, fit_preview, mask_runs, FileFormat, Format, JobHeader};
use lampshade::slice::profile::{PrinterProfile, Profiles};
use lampshade::slice::{job_header, slice_mesh, SliceOptions};
use std::path::{Path, PathBuf};

mod common;
use common::solids;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/chitu").join(name)
}

fn pixels(mask: &[u8]) -> u64 {
    mask_runs(mask).unwrap().iter().map(|r| r.1 as u64).sum()
}

#[test]
fn chitubox_stairs_ctb_reads_as_mariner_states() {
    let path = data("stairs.ctb");
    let mut r = format::open(&path).unwrap();
    let h = r.header().clone();
    // mariner test_ctb.py: bed (68.04, 120.96, 150.0) rounded to 4 places, layer height 0.05,
    // 400 layers, 1440 × 2560, 5621 s, layer ends, slicer 1.6.5.1, "ELEGOO MARS Pro".
    let round4 = |v: f32| (v as f64 * 1e4).round() / 1e4;
    assert_eq!(
        [round4(h.display_mm[0]), round4(h.display_mm[1]), round4(h.z_max_mm)],
        [68.04, 120.96, 150.0]
    );
    assert!((h.layer_height_mm as f64 - 0.05).abs() < 1e-9);
    assert_eq!(h.format, FileFormat { format: Format::Ctb, version: 3 });
    assert_eq!(h.layers, 400);
    assert_eq!(r.layer_count(), 400);
    assert_eq!(h.resolution_px, [1440, 2560]);
    assert_eq!(h.print_time_s, 5621.0);
    assert_eq!(h.printer_name, "ELEGOO MARS Pro");
    let ends: Vec<u64> = r.layer_spans().iter().map(|s| s.end).collect();
    assert_eq!(ends[..5], [26272, 28057, 29842, 31627, 33412]);
    assert_eq!(ends[395..], [822027, 824704, 827383, 830061, 832745]);
    let raw = ChituReader::open(&path, None).unwrap();
    let raw = raw.raw_header();
    assert!((raw.file.total_height_mm as f64 - 20.0).abs() < 1e-9);
    assert_eq!(raw.slicer.as_ref().unwrap().version_string(), "1.6.5.1");
    // The file is scrambled: its layers decode only through the key schedule.
    assert_eq!(raw.file.key, 0x2ae2_8209);
    // The rest of its settings, as its print parameters and layer records hold them.
    assert_eq!((h.aa, h.settings.bottom_layers), (4, 5));
    assert_eq!((h.settings.exposure_s, h.settings.bottom_exposure_s), (8.0, 60.0));
    assert_eq!(
        (h.settings.lift_mm, h.settings.lift_speed_mm_min, h.settings.retract_speed_mm_min),
        (5.0, 100.0, 150.0)
    );
    assert!(h.mirror_x, "projector type 1: LCD, mirrored");

    // Spans are contiguous from the first layer's record to the end of the file.
    let spans = r.layer_spans();
    assert_eq!(spans[0].start, 26272 - 1701 - 84);
    assert!(spans.windows(2).all(|w| w[0].end == w[1].start));
    let lit: Vec<u64> = (0..400)
        .map(|i| {
            let l = r.layer(i).unwrap();
            assert_eq!(pixels(&l.mask), 1440 * 2560, "layer {i}");
            assert_eq!(l.index, i);
            mask_runs(&l.mask).unwrap().iter().filter(|r| r.0 > 0).map(|r| r.1 as u64).sum()
        })
        .collect();
    // Stairs: every layer has its steps lit, and the top has fewer than the bottom.
    assert!(lit.iter().all(|&n| n > 1000), "{:?}", &lit[..5]);
    assert!(lit[399] < lit[0]);
    let l0 = r.layer_settings(0).unwrap();
    assert_eq!(
        (l0.z_mm, l0.exposure_s, l0.lift_mm, l0.lift_speed_mm_min, l0.pwm),
        (0.05, 60.0, 5.0, 90.0, 255)
    );
    // Its bottom records leave the retract speed 0: the header's holds.
    assert_eq!(l0.retract_speed_mm_min, 150.0);
    assert_eq!(r.layer_settings(399).unwrap().z_mm, 20.0);

    let p = r.previews().unwrap();
    assert_eq!(p.iter().map(|i| i.dimensions()).collect::<Vec<_>>(), [(400, 300), (200, 125)]);
    assert!(p[0].pixels().any(|px| px.0 != p[0].get_pixel(0, 0).0), "the large preview has a picture");
}

fn small_printer(format: Format, version: u32) -> PrinterProfile {
    PrinterProfile {
        name: "ChiTu test panel".into(),
        resolution_px: [320, 200],
        display_mm: [32.0, 20.0],
        z_max_mm: 40.0,
        mirror_x: true,
        mirror_y: false,
        format,
        format_version: Some(version),
    }
}

fn preview_images() -> Vec<RgbImage> {
    vec![
        RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 200])),
        RgbImage::from_fn(200, 125, |x, y| image::Rgb([30, (x + y) as u8, (x * 3) as u8])),
    ]
}

/// Slice a ring for `format`, write it with `format::create` and return the layers and the header.
fn write_ring(dir: &Path, format: Format, version: u32, aa: u8) -> (PathBuf, Vec<PrintLayer>, JobHeader) {
    let p = Profiles::builtin();
    let m = p.material("standard").unwrap();
    let printer = small_printer(format, version);
    let mesh = solids::closed_ring(8.0, 2.0, 1.5, 256);
    let mut layers = Vec::new();
    let opts = SliceOptions { layer_height_mm: Some(0.1), aa };
    let s = slice_mesh(&mesh, &printer, m, &opts, |l| {
        layers.push(l.layer);
        Ok(())
    })
    .unwrap();
    assert_eq!(s.layers, 15);
    let header = job_header(&printer, "standard", m, 0.1, aa, Some(&s));
    let path = dir.join(format!("ring-v{version}-aa{aa}.{}", format.extension()));
    let mut w = format::create(&path, &header).unwrap();
    for l in &layers {
        w.write_layer(l).unwrap();
    }
    assert!(!path.exists(), "the job appears under its name only when finished");
    assert!(format::part_path(&path).exists());
    w.finish(&header, &preview_images()).unwrap();
    assert!(!format::part_path(&path).exists());
    (path, layers, header)
}

/// The header a ChiTu file gives back for `h`: what its fields can hold.
fn as_stored(h: &JobHeader) -> JobHeader {
    let mut e = h.clone();
    // No material name field before v5; the print time is whole seconds; volume is stored in ml.
    e.material_name.clear();
    e.print_time_s = h.print_time_s.round();
    e.volume_mm3 = h.volume_mm3 / 1000.0 * 1000.0;
    // One retract speed except in the v4 block.
    if !(h.format.format == Format::Ctb && h.format.version >= 4) {
        e.settings.bottom_retract_speed_mm_min = h.settings.retract_speed_mm_min;
    }
    e
}

/// The runs (grey, length) of `mask` quantised as `format` stores them, equal neighbours merged.
fn stored_runs(format: Format, aa: u8, mask: &[u8]) -> Vec<(u8, u32)> {
    let mut out: Vec<(u8, u32)> = Vec::new();
    for (g, n) in mask_runs(mask).unwrap() {
        let s = format.stored_grey(aa, g);
        match out.last_mut() {
            Some(last) if last.0 == s => last.1 += n,
            _ => out.push((s, n)),
        }
    }
    out
}

fn check_round_trip(format: Format, version: u32, aa: u8) {
    let dir = tempfile::tempdir().unwrap();
    let (path, made, header) = write_ring(dir.path(), format, version, aa);
    let mut r = format::open(&path).unwrap();
    let what = format!("{format} v{version} aa {aa}");
    assert_eq!(r.header(), &as_stored(&header), "{what}");
    assert_eq!(r.layer_count(), made.len() as u32);
    let levels: std::collections::BTreeSet<u8> =
        made.iter().flat_map(|l| stored_runs(format, aa, &l.mask)).map(|r| r.0).collect();
    assert!(levels.len() > 2 || aa == 1, "{what}: the ring's edges have grey levels {levels:?}");
    for l in &made {
        let back = r.layer(l.index).unwrap();
        assert_eq!(
            mask_runs(&back.mask).unwrap(),
            stored_runs(format, aa, &l.mask),
            "{what} layer {}",
            l.index
        );
        let mut want = PrintLayer { mask: Vec::new(), ..l.clone() };
        if !(format == Format::Ctb && version >= 3) {
            // Without per-layer records a layer moves as the header says: one retract speed.
            want.retract_speed_mm_min = header.settings.retract_speed_mm_min;
        }
        assert_eq!(PrintLayer { mask: Vec::new(), ..back }, want, "{what} layer {}", l.index);
        assert_eq!(r.layer_settings(l.index).unwrap(), want, "{what} layer {}", l.index);
    }
    // Spans: one a layer, contiguous, each ending where the layer's (first plane's) data ends.
    let spans = r.layer_spans();
    let len = std::fs::metadata(&path).unwrap().len();
    assert_eq!(spans.len(), made.len());
    assert!(spans.windows(2).all(|w| w[0].end == w[1].start && w[0].start < w[0].end), "{what}: {spans:?}");
    let reader = ChituReader::open(&path, Format::from_path(&path)).unwrap();
    for (i, s) in spans.iter().enumerate() {
        let d = reader.layer_defs(i as u32);
        assert_eq!(d.len(), if format == Format::Ctb { 1 } else { aa as usize });
        assert_eq!(s.end, d[0].data_at + d[0].data_len as u64);
    }
    let last = reader.layer_defs(made.len() as u32 - 1);
    let end = last.last().unwrap();
    assert_eq!(end.data_at + end.data_len as u64, len, "{what}: the last layer ends the file");
    let raw = reader.raw_header();
    assert_eq!(raw.file.key != 0, format == Format::Ctb, "{what}: .ctb layers are scrambled, bit planes not");
    // A `.photon` stores each layer's bottom, the others its top.
    let z0 = reader.layer_defs(0)[0].z_mm;
    assert_eq!(z0, if format == Format::Photon { 0.0 } else { made[0].z_mm }, "{what}");
    assert_eq!(raw.file.total_height_mm, made.last().unwrap().z_mm);

    let previews = r.previews().unwrap();
    let sizes: Vec<(u32, u32)> = previews.iter().map(|p| p.dimensions()).collect();
    assert_eq!(sizes, format.preview_sizes(), "{what}");
    for (got, given) in previews.iter().zip(preview_images()) {
        let want = fit_preview(&given, got.width(), got.height());
        assert!(got.pixels().zip(want.pixels()).all(|(a, b)| a.0 == stored_colour(b.0)), "{what}");
    }
}

#[test]
fn ctb_v3_round_trips() {
    check_round_trip(Format::Ctb, 3, 8);
}

#[test]
fn ctb_v4_round_trips() {
    check_round_trip(Format::Ctb, 4, 16);
}

#[test]
fn cbddlp_round_trips_without_and_with_anti_aliasing() {
    check_round_trip(Format::Cbddlp, 2, 1);
    check_round_trip(Format::Cbddlp, 2, 4);
}

#[test]
fn photon_round_trips() {
    check_round_trip(Format::Photon, 2, 2);
}

fn error_of(path: &Path) -> String {
    match format::open(path) {
        Ok(mut r) => match (0..r.layer_count()).try_for_each(|i| r.layer(i).map(|_| ())) {
            Ok(()) => panic!("{} opened and read", path.display()),
            Err(e) => e.to_string(),
        },
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_truncated_file_is_refused_naming_where() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _) = write_ring(dir.path(), Format::Ctb, 3, 4);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.ctb");
    std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
    let e = error_of(&cut);
    assert!(e.contains("cut.ctb") && e.contains("layer 14") && e.contains("past the end"), "{e}");
    std::fs::write(&cut, &bytes[..100]).unwrap();
    let e = error_of(&cut);
    assert!(e.contains("cut.ctb") && e.contains("too short"), "{e}");
    // Cut inside the layer table: the table itself is named.
    let table_at = u32::from_le_bytes(bytes[0x40..0x44].try_into().unwrap()) as usize;
    std::fs::write(&cut, &bytes[..table_at + 40]).unwrap();
    let e = error_of(&cut);
    assert!(e.contains("layer table") && e.contains(&format!("byte {table_at}")), "{e}");

    let (path, _, _) = write_ring(dir.path(), Format::Cbddlp, 2, 4);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.cbddlp");
    std::fs::write(&cut, &bytes[..bytes.len() - 1]).unwrap();
    let e = error_of(&cut);
    assert!(e.contains("cut.cbddlp") && e.contains("layer 14 plane 3") && e.contains("past the end"), "{e}");
}

#[test]
fn corrupted_offsets_magic_and_data_are_refused_naming_where() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _) = write_ring(dir.path(), Format::Ctb, 4, 4);
    let bytes = std::fs::read(&path).unwrap();
    let bad = dir.path().join("bad.ctb");
    let patch = |at: usize, v: u32| {
        let mut b = bytes.clone();
        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        std::fs::write(&bad, &b).unwrap();
        error_of(&bad)
    };
    let len = bytes.len() as u32;
    let e = patch(0, 0x1234_5678);
    assert!(e.contains("bad.ctb") && e.contains("first bytes"), "{e}");
    let e = ChituReader::open(&bad, None).err().unwrap().to_string();
    assert!(e.contains("bad.ctb") && e.contains("magic at byte 0 is 0x12345678"), "{e}");
    let e = patch(4, 9);
    assert!(e.contains("bad.ctb") && e.contains("version 9 at byte 4"), "{e}");
    // The layer table's offset (byte 0x40) past the end.
    let e = patch(0x40, len - 10);
    assert!(e.contains("layer table") && e.contains("past the end"), "{e}");
    // The large preview's offset (byte 0x3C), then its data's offset (in its image header).
    let e = patch(0x3c, len + 5);
    assert!(e.contains("large preview") && e.contains(&format!("byte {}", len + 5)), "{e}");
    let e = patch(112 + 8, len);
    assert!(e.contains("large preview") && e.contains("past the end"), "{e}");
    // Layer 3's data offset in its table entry, past the end.
    let table_at = u32::from_le_bytes(bytes[0x40..0x44].try_into().unwrap()) as usize;
    let entry = table_at + 3 * 36;
    let e = patch(entry + 12, len);
    assert!(e.contains("layer 3") && e.contains(&format!("byte {entry}")), "{e}");
    // Layer 3's data length shortened: the data then does not cover the display.
    let data_len = u32::from_le_bytes(bytes[entry + 16..entry + 20].try_into().unwrap());
    let e = patch(entry + 16, data_len - 1);
    assert!(e.contains("layer 3") && (e.contains("64000") || e.contains("cut off")), "{e}");
    // A byte of layer 3's scrambled data flipped: it no longer decodes to the display.
    let data_at = u32::from_le_bytes(bytes[entry + 12..entry + 16].try_into().unwrap()) as usize;
    let mut b = bytes.clone();
    b[data_at + 1] ^= 0x80;
    std::fs::write(&bad, &b).unwrap();
    let e = error_of(&bad);
    assert!(e.contains("layer 3") && e.contains(&format!("byte {data_at}")), "{e}");
    // The v4 block's address past the end.
    let slicer_at = u32::from_le_bytes(bytes[0x68..0x6c].try_into().unwrap()) as usize;
    let e = patch(slicer_at + 64, len);
    assert!(e.contains("v4 parameter block") && e.contains("past the end"), "{e}");
}

#[test]
fn the_writer_refuses_what_the_layout_cannot_hold() {
    let dir = tempfile::tempdir().unwrap();
    let p = Profiles::builtin();
    let m = p.material("standard").unwrap();
    let mut printer = small_printer(Format::Ctb, 3);
    printer.mirror_y = true;
    let h = job_header(&printer, "standard", m, 0.1, 4, None);
    let e = format::create(&dir.path().join("y.ctb"), &h).err().unwrap().to_string();
    assert!(e.contains("y.ctb") && e.contains("mirror"), "{e}");
    // More layers than the header announced: the layer table has no room.
    let h = JobHeader { layers: 1, mirror_y: false, ..h };
    let mut w = format::create(&dir.path().join("n.ctb"), &h).unwrap();
    let empty = format::mask_from_runs([(0u8, 320 * 200)]);
    let layer =
        |index| PrintLayer { index, mask: empty.clone(), ..lampshade::slice::layer_settings(m, index, 0.1) };
    w.write_layer(&layer(0)).unwrap();
    let e = w.write_layer(&layer(1)).unwrap_err().to_string();
    assert!(e.contains("n.ctb") && e.contains("layer 1"), "{e}");
    // A mask of the wrong size.
    let mut w = format::create(&dir.path().join("s.ctb"), &h).unwrap();
    let short = PrintLayer { mask: format::mask_from_runs([(0u8, 100)]), ..layer(0) };
    let e = w.write_layer(&short).unwrap_err().to_string();
    assert!(e.contains("layer 0") && e.contains("100 pixels"), "{e}");
    drop(w);
    assert!(
        !format::part_path(&dir.path().join("s.ctb")).exists(),
        "an abandoned writer leaves no part file"
    );
}
