//! Make the README's preview sheet: a built-in vase shade and a sample photo through the whole
//! lithophane pipeline, then the preview of the result.
//!
//! `cargo run --release --example preview_sheet -- [photo] [out.png] [linear|beer-lambert]`
//! (defaults: `assets/astronaut.jpg`, `docs/preview.png`, `linear` as `generate` does).

use lampshade::litho::{self, image::load_gray, Params};
use lampshade::mesh::shapes;
use lampshade::preview::{preview_lithophane, Labels, Optics};
use std::path::PathBuf;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let photo = PathBuf::from(args.next().unwrap_or_else(|| "assets/astronaut.jpg".into()));
    let out = PathBuf::from(args.next().unwrap_or_else(|| "docs/preview.png".into()));
    let image = load_gray(&photo, 100_000_000)?;
    let surface = shapes::vase(60.0, 150.0, 256, 64);
    let optics = Optics::default();
    let curve = match args.next().as_deref() {
        None | Some("linear") => litho::Curve::Linear,
        Some("beer-lambert") => litho::Curve::BeerLambert { transmission_per_mm: optics.transmission_per_mm },
        Some(other) => anyhow::bail!("unknown curve {other:?}: linear or beer-lambert"),
    };
    let params = Params { tmin: optics.tmin, tmax: optics.tmax, curve, ..Params::default() };
    let t = Instant::now();
    let lith = litho::generate(&surface, &image, &params)?;
    eprintln!("generated {} faces in {:.2} s", lith.mesh.face_count(), t.elapsed().as_secs_f64());
    let labels = Labels {
        mesh: "lampshade.stl".into(),
        surface: "vase (lampshade surface --shape vase)".into(),
        image: Some(photo.display().to_string()),
        printer: None,
        material: None,
    };
    let t = Instant::now();
    let p = preview_lithophane(&lith, Some(&image), optics, &labels);
    eprintln!("preview in {:.2} s", t.elapsed().as_secs_f64());
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    p.write_png(&out)?;
    if let Some(f) = p.fidelity {
        println!("ssim {:.2} psnr {:.1} dB", f.ssim, f.psnr_db);
    }
    if let Some(s) = p.unmeasured_summary() {
        eprintln!("warning: {s}");
    }
    eprintln!("{}: written", out.display());
    Ok(())
}
