//! A closed ring (R = 50 mm, 2 mm wall) sliced at the Saturn 3 Ultra's full 11520 × 5120:
//! coverage per layer, the `.goo` round trip, exposures, and a part too large for the printer.

use lampshade::farm::pipeline::file_thumbnails;
use lampshade::job::PrintLayer;
use lampshade::preview::Optics;
use lampshade::slice::format::goo::{decode_runs, open_job, GooHeader, GooReader, GooWriter};
use lampshade::slice::profile::{Material, Profiles};
use lampshade::slice::{job_header, layer_settings, slice_mesh, slice_to_file, SliceError, SliceOptions};
use std::f64::consts::PI;

mod common;
use common::solids;

fn annulus() -> f64 {
    PI * (50.0f64.powi(2) - 48.0f64.powi(2))
}

/// Sum of grey / 255 over a layer's mask, in mm² of the Saturn 3 Ultra's 19 × 24 µm pixels.
fn lit_area(mask: &[u8]) -> f64 {
    let mut lit = 0f64;
    decode_runs(mask, |g, n| lit += g as f64 / 255.0 * n as f64).unwrap();
    lit * 0.019 * 0.024
}

fn ring_layers(aa: u8, material: &Material) -> Vec<PrintLayer> {
    let p = Profiles::builtin();
    // 4096 segments: the polygon's area is within 4e-7 of the circle's.
    let mesh = solids::closed_ring(50.0, 2.0, 0.4, 4096);
    let mut out = Vec::new();
    let opts = SliceOptions { layer_height_mm: Some(0.05), aa };
    slice_mesh(&mesh, p.printer("saturn3-ultra").unwrap(), material, &opts, |l| {
        out.push(l.layer);
        Ok(())
    })
    .unwrap();
    out
}

#[test]
fn every_layer_covers_the_annulus_area() {
    let p = Profiles::builtin();
    let m = p.material("standard").unwrap();
    for (aa, tol) in [(16u8, 5e-4), (1, 5e-3)] {
        let layers = ring_layers(aa, m);
        assert_eq!(layers.len(), 8);
        for l in &layers {
            let a = lit_area(&l.mask);
            let err = (a - annulus()).abs() / annulus();
            assert!(err < tol, "aa {aa} layer {}: {a:.4} mm² vs {:.4} ({err:.2e})", l.index, annulus());
        }
        if aa == 1 {
            for l in &layers {
                decode_runs(&l.mask, |g, _| assert!(g == 0 || g == 255)).unwrap();
            }
        }
    }
}

#[test]
fn goo_round_trips_with_every_checksum_and_header_field() {
    let p = Profiles::builtin();
    let printer = p.printer("saturn3-ultra").unwrap();
    let m = p.material("standard").unwrap();
    let mesh = solids::closed_ring(50.0, 2.0, 0.6, 2048);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ring.goo");
    let mut w =
        GooWriter::create(&path, GooHeader::from_job(&job_header(printer, "standard", m, 0.05, 16, None)))
            .unwrap();
    let mut made = Vec::new();
    let opts = SliceOptions { layer_height_mm: Some(0.05), aa: 16 };
    let s = slice_mesh(&mesh, printer, m, &opts, |l| {
        w.write_print_layer(&l.layer)?;
        made.push(l.layer);
        Ok(())
    })
    .unwrap();
    assert!(!path.exists(), "the job appears under its name only when finished");
    let written =
        w.finish(GooHeader::from_job(&job_header(printer, "standard", m, 0.05, 16, Some(&s)))).unwrap();
    assert!(!dir.path().join("ring.goo.part").exists());

    let mut r = GooReader::open(&path).unwrap();
    assert_eq!(r.header(), &written);
    let h = r.header().clone();
    assert_eq!((h.total_layers, h.x_resolution, h.y_resolution), (12, 11520, 5120));
    assert_eq!((h.x_size_mm, h.y_size_mm, h.layer_thickness_mm), (218.88, 122.88, 0.05));
    assert_eq!((h.bottom_layers, h.transition_layers, h.anti_aliasing_level), (5, 4, 16));
    assert_eq!(h.printer_name, "Elegoo Saturn 3 Ultra");
    assert!((h.total_volume_mm3 as f64 - annulus() * 0.6).abs() / (annulus() * 0.6) < 1e-3);
    for l in &made {
        let (def, data) = r.read_layer(l.index).unwrap();
        // Layer checksum: NOT of the byte sum of the chunks, as the spec says.
        let sum = data[1..data.len() - 1].iter().fold(0u8, |s, &b| s.wrapping_add(b));
        assert_eq!(data[data.len() - 1], !sum);
        assert_eq!(data, l.mask, "layer {}: the printer gets the same bytes as the file", l.index);
        assert_eq!((def.z_mm, def.exposure_s, def.pwm), (l.z_mm, l.exposure_s, l.pwm as u16));
    }
    // The printer link's entry point reads the same layers back.
    let mut job = open_job(&path).unwrap();
    assert_eq!(job.layer_count(), 12);
    for l in &made {
        assert_eq!(&job.layer(l.index).unwrap(), l);
    }

    // File layout: header, then layers, then the 11-byte ending.
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..4], b"V3.0");
    assert_eq!(&bytes[bytes.len() - 11..], &[0, 0, 0, 7, 0, 0, 0, 0x44, 0x4c, 0x50, 0]);
    // A flipped bit in a layer is caught by its checksum.
    let mut bad = bytes.clone();
    let at = 195_477 + 66 + 4 + 10;
    bad[at] ^= 0x01;
    let bad_path = dir.path().join("bad.goo");
    std::fs::write(&bad_path, &bad).unwrap();
    let e = GooReader::open(&bad_path).unwrap().read_layer(0).unwrap_err().to_string();
    assert!(e.contains("bad.goo") && e.contains("layer 0") && e.contains("checksum"), "{e}");
    std::fs::write(&bad_path, &bytes[..bytes.len() - 5]).unwrap();
    assert!(GooReader::open(&bad_path).is_err());
}

#[test]
fn bottom_and_transition_layers_get_their_exposures() {
    let base = Profiles::builtin().material("standard").unwrap().clone();
    let m =
        Material { bottom_layers: 2, transition_layers: 3, bottom_exposure_s: 20.0, exposure_s: 4.0, ..base };
    let layers = ring_layers(16, &m);
    let e: Vec<f32> = layers.iter().map(|l| l.exposure_s).collect();
    assert_eq!(e, vec![20.0, 20.0, 16.0, 12.0, 8.0, 4.0, 4.0, 4.0]);
    for l in &layers {
        let bottom = l.index < 2;
        assert_eq!(l.lift_mm, if bottom { m.bottom_lift_mm } else { m.lift_mm } as f32);
        assert_eq!(
            l.lift_speed_mm_min,
            if bottom { m.bottom_lift_speed_mm_min } else { m.lift_speed_mm_min } as f32
        );
        assert_eq!(
            l.light_off_delay_s,
            if bottom { m.bottom_light_off_delay_s } else { m.light_off_delay_s } as f32
        );
        let expect = layer_settings(&m, l.index, 0.05);
        assert_eq!(PrintLayer { mask: Vec::new(), ..l.clone() }, expect);
    }
}

#[test]
fn a_part_too_large_fails_naming_the_overflow() {
    let p = Profiles::builtin();
    let mesh = solids::closed_ring(70.0, 2.0, 270.0, 256);
    let mut called = false;
    let e = slice_mesh(
        &mesh,
        p.printer("saturn3-ultra").unwrap(),
        p.material("standard").unwrap(),
        &SliceOptions::default(),
        |_| {
            called = true;
            Ok(())
        },
    )
    .unwrap_err();
    assert!(!called);
    let SliceError::TooLarge { overflow, .. } = &e else { panic!("{e}") };
    assert_eq!(overflow[0], 0.0, "140 mm fits the 218.88 mm x side");
    assert!((overflow[1] - (140.0 - 122.88)).abs() < 0.01, "{overflow:?}");
    assert!((overflow[2] - 10.0).abs() < 1e-9, "{overflow:?}");
    let msg = e.to_string();
    assert!(msg.contains("17.1") && msg.contains("in y") && msg.contains("10.00 mm in z"), "{msg}");
}

#[test]
fn slice_to_file_writes_previews_and_no_file_for_a_part_too_large() {
    let p = Profiles::builtin();
    let (printer, m) = (p.printer("saturn3-ultra").unwrap(), p.material("standard").unwrap());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ring.goo");
    let mesh = solids::closed_ring(50.0, 2.0, 0.2, 1024);
    let mut passed = Vec::new();
    let render = |sizes: &[(u32, u32)]| file_thumbnails(&mesh, &Optics::default(), sizes);
    let s = slice_to_file(&mesh, printer, "standard", m, &SliceOptions::default(), render, &out, |l| {
        passed.push(l.layer.clone());
        Ok(())
    })
    .unwrap();
    assert_eq!(s.layers, 4);
    let mut r = GooReader::open(&out).unwrap();
    let h = r.header().clone();
    assert_eq!(h.total_layers, 4);
    assert!(h.printing_time_s > 0 && h.file_time.len() == 19);
    // The previews show the part: not one flat colour.
    for preview in [&h.small_preview, &h.big_preview] {
        assert!(preview.iter().any(|&c| c != preview[0]));
    }
    for l in &passed {
        assert_eq!(r.read_layer(l.index).unwrap().1, l.mask);
    }
    let big = solids::closed_ring(70.0, 2.0, 1.0, 64);
    let out2 = dir.path().join("big.goo");
    let render = |sizes: &[(u32, u32)]| file_thumbnails(&big, &Optics::default(), sizes);
    let e = slice_to_file(&big, printer, "standard", m, &SliceOptions::default(), render, &out2, |_| Ok(()))
        .unwrap_err();
    assert!(matches!(e, SliceError::TooLarge { .. }));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "only ring.goo: no partial files");
}

// The fixture's own checks: the solids the slicer tests rely on are what they claim.
#[test]
fn voxel_blocks_are_closed_outward_and_have_their_volume() {
    let b = solids::block([2.0, 3.0, 4.0]);
    assert_eq!(b.face_count(), 12);
    assert!((b.signed_volume() - 24.0).abs() < 1e-9);
    // An L of three cells: closed, 2-manifold, volume 3 cells.
    let l = solids::voxels(&[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [1.0, 2.0, 0.5]);
    assert!(lampshade::mesh::topology::edge_report(&l).is_closed_manifold());
    assert!((l.signed_volume() - 3.0).abs() < 1e-9);
}

#[test]
fn ring_volume_is_the_annulus_times_height() {
    let m = solids::closed_ring(50.0, 2.0, 3.0, 2048);
    let exact = PI * (50.0f64.powi(2) - 48.0f64.powi(2)) * 3.0;
    assert!((m.signed_volume() - exact).abs() / exact < 1e-5, "{}", m.signed_volume());
}

#[test]
fn shell_is_outward_and_has_the_stated_faces() {
    let m = solids::lampshade_shell(150.0, 20, 64);
    assert_eq!(m.face_count(), 4 * 20 * 64 + 4 * 64);
    assert!(m.signed_volume() > 0.0);
}
