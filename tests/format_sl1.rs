//! Prusa `.sl1` / `.sl1s`: PrusaSlicer 2.9's file read and compared with this project's slice of the
//! same model; round trips of a sliced ring on the SL1's and SL1S's panels; where the portrait
//! quarter turn puts the model; strict errors (truncated archive, missing or wrong layer).

use lampshade::job::PrintLayer;
use lampshade::slice::format::{self, mask_runs, FileFormat, Format, JobHeader};
use lampshade::slice::profile::{Material, PrinterProfile};
use lampshade::slice::{job_header, slice_mesh, SliceOptions, SlicedLayer};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

mod common;
use common::solids;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/sl1").join(name)
}

/// `key = value` lines of an ini file.
fn ini(path: &Path) -> BTreeMap<String, String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

/// Σ grey / 255 over a mask, in pixels; also checks it covers exactly `pixels`.
fn lit_pixels(mask: &[u8], pixels: u64) -> f64 {
    let runs = mask_runs(mask).unwrap();
    assert_eq!(runs.iter().map(|r| r.1 as u64).sum::<u64>(), pixels, "the mask covers the display");
    runs.iter().map(|&(g, n)| g as f64 / 255.0 * n as f64).sum()
}

/// A material of the firmware's shape: one bottom layer, `fade − 2` stepped ones.
fn sl1_material(exposure: f64, first: f64, fade: u32, layer_mm: f64) -> Material {
    Material {
        name: "sl1 test resin".into(),
        layer_height_mm: layer_mm,
        exposure_s: exposure,
        bottom_layers: 1,
        bottom_exposure_s: first,
        transition_layers: fade - 2,
        lift_mm: 5.0,
        lift_speed_mm_min: 180.0,
        bottom_lift_mm: 8.0,
        bottom_lift_speed_mm_min: 60.0,
        retract_speed_mm_min: 210.0,
        bottom_retract_speed_mm_min: 120.0,
        light_off_delay_s: 0.5,
        bottom_light_off_delay_s: 1.0,
        pwm: 200,
        bottom_pwm: 255,
        density_g_ml: 1.1,
        price_per_litre: 30.0,
    }
}

#[test]
fn prusaslicer_29_file_matches_our_slice_of_the_same_model() {
    let settings = ini(&data("ps29_model.sl1.ini"));
    let num = |k: &str| settings[k].parse::<f64>().unwrap();
    let mut r = format::open(&data("ps29_model.sl1")).unwrap();
    let h = r.header().clone();
    // The header says what the .ini set.
    let res = [num("display_pixels_x") as u32, num("display_pixels_y") as u32];
    assert_eq!(h.format, FileFormat::new(Format::Sl1));
    assert_eq!(h.resolution_px, res);
    assert_eq!(h.display_mm, [num("display_width") as f32, num("display_height") as f32]);
    assert_eq!(h.layer_height_mm, num("layer_height") as f32);
    assert_eq!(h.settings.exposure_s, num("exposure_time") as f32);
    assert_eq!(h.settings.bottom_exposure_s, num("initial_exposure_time") as f32);
    assert_eq!((h.settings.bottom_layers, h.settings.transition_layers), (1, num("faded_layers") as u32 - 2));
    assert_eq!(h.z_max_mm, num("max_print_height") as f32);
    assert_eq!(
        (h.mirror_x, h.mirror_y),
        (settings["display_mirror_x"] == "1", settings["display_mirror_y"] == "1")
    );
    assert!(r.previews().unwrap().is_empty(), "the command line renders no thumbnails");
    // The firmware's fade over 3 layers: 30 s, half way, then 6 s.
    let e: Vec<f32> = (0..4).map(|i| r.layer_settings(i).unwrap().exposure_s).collect();
    assert_eq!(e, [30.0, 18.0, 6.0, 6.0]);

    // This project's slice of the same model on the same printer. PrusaSlicer slices along the
    // STL's z; our slicer stands the mesh's +y up (plate = mesh (x, −z, y)), so the mesh is first
    // turned z-up → y-up, a proper rotation. Areas are compared, not pixels: they do not depend on
    // where on the plate either slicer put the part, nor on its turn or mirror.
    let mut mesh = lampshade::mesh::io::read_mesh(&data("model.stl")).unwrap();
    for p in &mut mesh.positions {
        *p = [p[0], p[2], -p[1]];
    }
    let printer = PrinterProfile {
        name: "ps29 test printer".into(),
        resolution_px: res,
        display_mm: [num("display_width"), num("display_height")],
        z_max_mm: num("max_print_height"),
        mirror_x: true,
        mirror_y: false,
        format: Format::Sl1,
        format_version: None,
    };
    let m = sl1_material(6.0, 30.0, 3, num("layer_height"));
    let mut ours = Vec::new();
    slice_mesh(&mesh, &printer, &m, &SliceOptions { layer_height_mm: None, aa: 16 }, |l: SlicedLayer| {
        ours.push(l.lit_area_mm2);
        Ok(())
    })
    .unwrap();
    assert_eq!(r.layer_count(), ours.len() as u32, "layer count");
    assert_eq!(h.layers, ours.len() as u32);
    let pixel_mm2 = (num("display_width") / res[0] as f64) * (num("display_height") / res[1] as f64);
    let pixels = res[0] as u64 * res[1] as u64;
    // 0.5 % of every layer; at the cone's tip (under 1 mm², a few hundred pixels down to half of
    // one) that is a fraction of a pixel, and the two rasterisers (PrusaSlicer's AGG coverage at
    // 1/256-pixel coordinates, our exact areas) differ there by up to about one pixel of area in
    // all, so those layers get one pixel on top. Layers of 1 mm² and more must meet 0.5 % alone.
    let mut worst = (0.0f64, 0u32);
    let mut tip_layers = 0;
    for i in 0..r.layer_count() {
        let layer = r.layer(i).unwrap();
        let (theirs, mine) = (lit_pixels(&layer.mask, pixels) * pixel_mm2, ours[i as usize]);
        let diff = (theirs - mine).abs();
        let rel = diff / mine;
        if mine >= 1.0 {
            if rel > worst.0 {
                worst = (rel, i);
            }
            assert!(
                rel < 5e-3,
                "layer {i}: PrusaSlicer lights {theirs:.4} mm², we {mine:.4} mm² ({:.3} %)",
                rel * 100.0
            );
        } else {
            tip_layers += 1;
            assert!(
                diff <= 5e-3 * mine + pixel_mm2,
                "layer {i}: PrusaSlicer lights {theirs:.5} mm², we {mine:.5} mm² ({:.2} pixels apart)",
                diff / pixel_mm2
            );
        }
    }
    assert!(tip_layers < 20, "{tip_layers} layers under 1 mm²: the comparison is mostly the 0.5 % one");
    eprintln!(
        "largest difference over 1 mm²: {:.3} % at layer {}; {tip_layers} tip layers",
        worst.0 * 100.0,
        worst.1
    );
    let spans = r.layer_spans();
    let len = std::fs::metadata(data("ps29_model.sl1")).unwrap().len();
    assert_eq!(spans.len(), ours.len());
    assert!(
        spans.windows(2).all(|w| w[0].end <= w[1].start)
            && spans.iter().all(|s| s.start < s.end && s.end <= len)
    );
}

/// A printer with a Prusa panel as PrusaSlicer's profile gives it (portrait: x the long side).
fn prusa_printer(format: Format) -> PrinterProfile {
    let (res, mm) = match format {
        Format::Sl1 => ([2560, 1440], [120.96, 68.04]),
        _ => ([2560, 1620], [128.0, 81.0]),
    };
    PrinterProfile {
        name: format!("Original Prusa {}", if format == Format::Sl1 { "SL1" } else { "SL1S SPEED" }),
        resolution_px: res,
        display_mm: mm,
        z_max_mm: 150.0,
        mirror_x: true,
        mirror_y: false,
        format,
        format_version: None,
    }
}

/// Slice `mesh` for `printer`, write it with `format::create` at `path`, return header and layers.
fn write_job(
    mesh: &lampshade::mesh::TriMesh,
    printer: &PrinterProfile,
    m: &Material,
    path: &Path,
) -> (JobHeader, Vec<PrintLayer>) {
    let opts = SliceOptions { layer_height_mm: None, aa: 16 };
    let mut layers = Vec::new();
    let summary = slice_mesh(mesh, printer, m, &opts, |l| {
        layers.push(l.layer);
        Ok(())
    })
    .unwrap();
    let mut w =
        format::create(path, &job_header(printer, "sl1-test", m, m.layer_height_mm, opts.aa, None)).unwrap();
    for l in &layers {
        w.write_layer(l).unwrap();
    }
    let header = job_header(printer, "sl1-test", m, m.layer_height_mm, opts.aa, Some(&summary));
    let previews: Vec<image::RgbImage> = printer
        .format
        .preview_sizes()
        .iter()
        .map(|&(pw, ph)| {
            image::RgbImage::from_fn(pw, ph, |x, y| image::Rgb([x as u8, y as u8, (x ^ y) as u8]))
        })
        .collect();
    w.finish(&header, &previews).unwrap();
    (header, layers)
}

/// Entry names and PNG sizes of the archive at `path`.
fn png_sizes(path: &Path) -> BTreeMap<String, (u32, u32)> {
    let mut z = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut out = BTreeMap::new();
    for i in 0..z.len() {
        let mut f = z.by_index(i).unwrap();
        if f.name().ends_with(".png") {
            let mut b = Vec::new();
            f.read_to_end(&mut b).unwrap();
            out.insert(f.name().to_string(), image::load_from_memory(&b).unwrap().to_rgb8().dimensions());
        }
    }
    out
}

fn round_trip(format: Format) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("ring.{}", format.extension()));
    let printer = prusa_printer(format);
    let m = sl1_material(2.5, 30.0, 6, 0.05);
    let mesh = solids::closed_ring(12.0, 2.0, 1.0, 256);
    let (header, layers) = write_job(&mesh, &printer, &m, &path);
    assert!(!format::part_path(&path).exists(), "the .part is renamed away");
    let mut r = format::open(&path).unwrap();
    assert_eq!(r.header(), &header);
    assert_eq!(r.layer_count(), layers.len() as u32);
    for (i, l) in layers.iter().enumerate() {
        let back = r.layer(i as u32).unwrap();
        assert_eq!(mask_runs(&back.mask).unwrap(), mask_runs(&l.mask).unwrap(), "layer {i}'s runs");
        assert_eq!(
            PrintLayer { mask: Vec::new(), ..back },
            PrintLayer { mask: Vec::new(), ..l.clone() },
            "layer {i}"
        );
        assert_eq!(r.layer_settings(i as u32).unwrap(), PrintLayer { mask: Vec::new(), ..l.clone() });
    }
    let previews = r.previews().unwrap();
    assert_eq!(previews.iter().map(|p| p.dimensions()).collect::<Vec<_>>(), format.preview_sizes());
    assert_eq!(previews[1].get_pixel(300, 200).0, [44, 200, (300u32 ^ 200) as u8]);
    // The PNGs have the printer's own panel size (the firmware's screen), not the profile's x × y.
    let sizes = png_sizes(&path);
    let panel = if format == Format::Sl1 { (1440, 2560) } else { (1620, 2560) };
    assert_eq!(sizes["ring00000.png"], panel);
    assert_eq!(sizes.len(), layers.len() + 2, "layers and two thumbnails");
    let mut config = String::new();
    zip::ZipArchive::new(std::fs::File::open(&path).unwrap())
        .unwrap()
        .by_name("config.ini")
        .unwrap()
        .read_to_string(&mut config)
        .unwrap();
    let model = if format == Format::Sl1 { "SL1" } else { "SL1S" };
    assert!(config.contains(&format!("printerModel = {model}\n")), "{config}");
    assert!(config.contains("numFade = 6\n") && config.contains("jobDir = ring\n"), "{config}");
}

#[test]
fn sl1_round_trip_gives_back_header_masks_and_settings() {
    round_trip(Format::Sl1);
}

#[test]
fn sl1s_round_trip_gives_back_header_masks_and_settings() {
    round_trip(Format::Sl1s);
}

#[test]
fn a_landscape_display_round_trips_row_by_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("small.sl1");
    let printer = PrinterProfile {
        name: "small".into(),
        resolution_px: [400, 300],
        display_mm: [40.0, 30.0],
        z_max_mm: 20.0,
        mirror_x: false,
        mirror_y: true,
        format: Format::Sl1,
        format_version: None,
    };
    let m = sl1_material(3.2, 35.0, 2, 0.1);
    let (header, layers) = write_job(&solids::closed_ring(12.0, 2.0, 1.0, 128), &printer, &m, &path);
    let mut r = format::open(&path).unwrap();
    assert_eq!(r.header(), &header);
    for (i, l) in layers.iter().enumerate() {
        assert_eq!(mask_runs(&r.layer(i as u32).unwrap().mask).unwrap(), mask_runs(&l.mask).unwrap());
    }
    assert_eq!(png_sizes(&path)["small00000.png"], (400, 300));
}

/// An L on the plate: a bar along +x and a stub towards +y at the bar's low-x end.
#[test]
fn portrait_puts_the_model_where_prusaslicer_does() {
    // Mesh cells (x, up, z); the plate's y is the mesh's −z.
    let mut cells: Vec<[i32; 3]> = (0..8).map(|x| [x, 0, 0]).collect();
    cells.extend((1..4).map(|y| [0, 0, -y]));
    let mesh = solids::voxels(&cells, [1.0, 1.0, 1.0]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ell.sl1s");
    write_job(&mesh, &prusa_printer(Format::Sl1s), &sl1_material(2.5, 30.0, 3, 0.05), &path);
    let mut z = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
    let mut b = Vec::new();
    z.by_name("ell00010.png").unwrap().read_to_end(&mut b).unwrap();
    let img = image::load_from_memory(&b).unwrap().to_luma8();
    let lit: Vec<(u32, u32)> =
        img.enumerate_pixels().filter(|p| p.2 .0[0] > 127).map(|p| (p.0, p.1)).collect();
    let (cmin, cmax) = (lit.iter().map(|p| p.0).min().unwrap(), lit.iter().map(|p| p.0).max().unwrap());
    let (rmin, rmax) = (lit.iter().map(|p| p.1).min().unwrap(), lit.iter().map(|p| p.1).max().unwrap());
    // PrusaSlicer's portrait raster with display_mirror_x = 1, display_mirror_y = 0 (the SL1S
    // profile): column = +y, row = height − x (RasterBase::Trafo: XY swapped, x unmirrored, y
    // mirrored for a top-left origin). 20 px a mm: the bar is 8 mm of rows, the L 4 mm of columns.
    assert!(
        (rmax - rmin).abs_diff(160) <= 2 && (cmax - cmin).abs_diff(80) <= 2,
        "{cmin}..{cmax} × {rmin}..{rmax}"
    );
    // The stub's tip (largest y: largest column) lies at the bar's low-x end (largest rows).
    let tip: Vec<u32> = lit.iter().filter(|p| p.0 == cmax).map(|p| p.1).collect();
    assert!(tip.iter().all(|&r| r > rmax - 21), "stub tip rows {tip:?}, bar rows {rmin}..{rmax}");
    // The bar's high-x end (smallest rows) lies at the low-y side (smallest columns).
    let end: Vec<u32> = lit.iter().filter(|p| p.1 == rmin).map(|p| p.0).collect();
    assert!(end.iter().all(|&c| c < cmin + 21), "bar end columns {end:?}");
}

/// Copy the archive at `from` to `to`, replacing (or with `None` dropping) entry `name`.
fn rebuild(from: &Path, to: &Path, name: &str, with: Option<&[u8]>) {
    let mut src = zip::ZipArchive::new(std::fs::File::open(from).unwrap()).unwrap();
    let mut out = zip::ZipWriter::new(std::fs::File::create(to).unwrap());
    for i in 0..src.len() {
        let f = src.by_index_raw(i).unwrap();
        if f.name() == name {
            if let Some(bytes) = with {
                out.start_file(name, zip::write::SimpleFileOptions::default()).unwrap();
                out.write_all(bytes).unwrap();
            }
            continue;
        }
        out.raw_copy_file(f).unwrap();
    }
    out.finish().unwrap();
}

#[test]
fn broken_archives_are_errors_naming_the_file_and_the_entry() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("ring.sl1");
    let printer =
        PrinterProfile { resolution_px: [400, 300], display_mm: [40.0, 30.0], ..prusa_printer(Format::Sl1) };
    write_job(&solids::closed_ring(12.0, 2.0, 0.5, 64), &printer, &sl1_material(2.5, 30.0, 3, 0.05), &good);
    let bytes = std::fs::read(&good).unwrap();

    // Cut off: no central directory.
    let cut = dir.path().join("cut.sl1");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = format::open(&cut).err().expect("a truncated archive must fail").to_string();
    assert!(e.contains("cut.sl1") && e.contains("zip"), "{e}");

    // One layer gone.
    let gap = dir.path().join("gap.sl1");
    rebuild(&good, &gap, "ring00003.png", None);
    let e = format::open(&gap).err().expect("a missing layer must fail").to_string();
    assert!(e.contains("gap.sl1") && e.contains("layer 3") && e.contains("ring00003.png"), "{e}");

    // One layer of another size: found when that layer is read, naming it.
    let mut small = Vec::new();
    image::GrayImage::new(300, 400)
        .write_to(&mut std::io::Cursor::new(&mut small), image::ImageFormat::Png)
        .unwrap();
    let odd = dir.path().join("odd.sl1");
    rebuild(&good, &odd, "ring00004.png", Some(&small));
    let mut r = format::open(&odd).unwrap();
    r.layer(3).unwrap();
    let e = r.layer(4).unwrap_err().to_string();
    assert!(e.contains("odd.sl1") && e.contains("ring00004.png") && e.contains("(300, 400)"), "{e}");

    // An extra layer image the firmware would print but config.ini does not count.
    let extra = dir.path().join("extra.sl1");
    let mut src = zip::ZipArchive::new(std::fs::File::open(&good).unwrap()).unwrap();
    let mut out = zip::ZipWriter::new(std::fs::File::create(&extra).unwrap());
    for i in 0..src.len() {
        out.raw_copy_file(src.by_index_raw(i).unwrap()).unwrap();
    }
    out.start_file("ring00010.png", zip::write::SimpleFileOptions::default()).unwrap();
    out.write_all(&small).unwrap();
    out.finish().unwrap();
    let e = format::open(&extra).err().expect("an uncounted layer must fail").to_string();
    assert!(e.contains("ring00010.png") && e.contains("10 layers"), "{e}");

    // A number that does not parse.
    let mut config = String::new();
    src.by_name("config.ini").unwrap().read_to_string(&mut config).unwrap();
    let bad = dir.path().join("bad.sl1");
    rebuild(&good, &bad, "config.ini", Some(config.replace("expTime = 2.5", "expTime = 2,5").as_bytes()));
    let e = format::open(&bad).err().expect("a bad number must fail").to_string();
    assert!(e.contains("bad.sl1") && e.contains("config.ini") && e.contains("expTime = 2,5"), "{e}");
}

#[test]
fn a_material_with_several_bottom_layers_is_refused_before_any_file_exists() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("job.sl1s");
    let printer = prusa_printer(Format::Sl1s);
    let m = Material { bottom_layers: 5, ..sl1_material(2.5, 30.0, 6, 0.05) };
    let e = format::create(&path, &job_header(&printer, "standard", &m, 0.05, 16, None))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("5 bottom layers") && e.contains("job.sl1s"), "{e}");
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none(), "no file, no .part");
}

/// Debian's PrusaSlicer exports `.sl1s` for the SL1S profile's portrait panel: read it back.
#[test]
fn prusaslicer_cli_sl1s_reads_back_when_installed() {
    let Ok(out) = std::process::Command::new("which").arg("prusa-slicer").output() else {
        eprintln!("skipped: `which` did not run");
        return;
    };
    if !out.status.success() {
        eprintln!("skipped: prusa-slicer is not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ini_path = dir.path().join("sl1s.ini");
    std::fs::write(
        &ini_path,
        "printer_technology = SLA\nprinter_model = SL1S\nprinter_variant = default\nsupports_enable = 0\n\
         pad_enable = 0\nlayer_height = 0.05\ninitial_layer_height = 0.05\nfaded_layers = 4\nexposure_time = 2\n\
         initial_exposure_time = 25\ndisplay_pixels_x = 2560\ndisplay_pixels_y = 1620\ndisplay_width = 128\n\
         display_height = 81\ndisplay_orientation = portrait\ndisplay_mirror_x = 1\ndisplay_mirror_y = 0\n\
         max_print_height = 150\n",
    )
    .unwrap();
    let job = dir.path().join("model.sl1s");
    let status = std::process::Command::new("prusa-slicer")
        .args(["--export-sla", "--load"])
        .arg(&ini_path)
        .arg("--output")
        .arg(&job)
        .arg(data("model.stl"))
        .status()
        .unwrap();
    assert!(status.success(), "prusa-slicer --export-sla failed");
    let mut r = format::open(&job).unwrap();
    let h = r.header().clone();
    assert_eq!(h.format.format, Format::Sl1s);
    assert_eq!(h.resolution_px, [2560, 1620]);
    assert_eq!((h.mirror_x, h.mirror_y), (true, false));
    assert_eq!(
        (h.settings.exposure_s, h.settings.bottom_exposure_s, h.settings.transition_layers),
        (2.0, 25.0, 2)
    );
    let pixels = 2560 * 1620;
    let area: f64 = (0..r.layer_count()).map(|i| lit_pixels(&r.layer(i).unwrap().mask, pixels)).sum();
    assert!(area > 0.0, "the model is lit");
    assert_eq!(png_sizes(&job).values().next(), Some(&(1620, 2560)));
}

/// Reads an `.sl1`/`.sl1s` with Python's zipfile (every entry's CRC-32 checked) and Pillow:
/// config.ini's keys, and per layer PNG its name, mode, size and Σ grey.
const PY_READ_SL1: &str = r#"
import sys, json, zipfile, io
from PIL import Image
z = zipfile.ZipFile(sys.argv[1])
bad = z.testzip()
config = dict(l.split(" = ", 1) for l in z.read("config.ini").decode().splitlines() if " = " in l)
layers = []
for name in sorted(n for n in z.namelist() if n.endswith(".png") and not n.startswith("thumbnail/")):
    im = Image.open(io.BytesIO(z.read(name)))
    im.load()
    layers.append({"name": name, "mode": im.mode, "size": list(im.size), "grey": sum(im.getdata())})
print(json.dumps({"bad": bad, "config": config, "layers": layers}))
"#;

/// Python's zipfile and Pillow (a zip and PNG reader nobody here wrote) read our `.sl1s` as PrusaSlicer
/// would: every CRC good, config.ini's counts and times, one 8-bit grey PNG per layer of the panel's
/// size whose grey sum is the mask's. Skips where python3 with Pillow is not installed.
#[test]
fn python_zipfile_and_pillow_read_our_sl1s() {
    let probe = std::process::Command::new("python3").args(["-c", "import PIL, zipfile"]).output();
    if !probe.is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: python3 with Pillow is not available (pip install pillow)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ring.sl1s");
    let printer = prusa_printer(Format::Sl1s);
    let m = sl1_material(2.0, 25.0, 4, 0.05);
    let (header, layers) = write_job(&solids::closed_ring(12.0, 2.0, 1.0, 256), &printer, &m, &path);
    let out = std::process::Command::new("python3").arg("-c").arg(PY_READ_SL1).arg(&path).output().unwrap();
    assert!(out.status.success(), "python: {}", String::from_utf8_lossy(&out.stderr));
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(py["bad"].is_null(), "zipfile found a bad CRC in {}", py["bad"]);
    let config = &py["config"];
    let count = |k: &str| config[k].as_str().unwrap().parse::<usize>().unwrap();
    assert_eq!(count("numFast") + count("numSlow"), layers.len());
    assert_eq!(config["expTime"].as_str().unwrap().parse::<f32>().unwrap(), header.settings.exposure_s);
    assert_eq!(
        config["expTimeFirst"].as_str().unwrap().parse::<f32>().unwrap(),
        header.settings.bottom_exposure_s
    );
    assert_eq!(config["printerModel"], "SL1S");
    let got = py["layers"].as_array().unwrap();
    assert_eq!(got.len(), layers.len());
    for (i, (l, g)) in layers.iter().zip(got).enumerate() {
        assert_eq!(g["name"], format!("ring{i:05}.png"));
        assert_eq!(
            (g["mode"].as_str(), &g["size"]),
            (Some("L"), &serde_json::json!([1620, 2560])),
            "layer {i}"
        );
        let grey: u64 = mask_runs(&l.mask).unwrap().iter().map(|&(v, n)| v as u64 * n as u64).sum();
        assert!(grey > 0, "layer {i} is lit");
        assert_eq!(g["grey"].as_u64().unwrap(), grey, "layer {i}: Pillow's Σ grey is the mask's");
    }
}
