//! `lampshade preview`: a sheet of the lampshade lit from inside, with its fidelity score.

use anyhow::{bail, Context};
use lampshade::litho::{self, image};
use lampshade::mesh::io::{self, ReadOptions};
use lampshade::mesh::{topology, TriMesh};
use lampshade::preview::{self, flatmap::FlatRect, Labels, MapToCompare, Optics, SheetInput};
use std::path::{Path, PathBuf};

/// Arguments of `lampshade preview`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The closed lampshade (as written by `generate`): STL, OBJ or PLY.
    #[arg(long)]
    pub mesh: PathBuf,
    /// The open surface it was made from (its inner wall).
    #[arg(long)]
    pub surface: PathBuf,
    /// The photo it was made from; without it there is no fidelity score.
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Thinnest wall in mm the lampshade was made with.
    #[arg(long, default_value_t = lampshade::litho::DEFAULT_TMIN_MM)]
    pub tmin: f64,
    /// Thickest wall in mm the lampshade was made with.
    #[arg(long, default_value_t = lampshade::litho::DEFAULT_TMAX_MM)]
    pub tmax: f64,
    /// Fraction of light 1 mm of the material lets through, in (0, 1).
    #[arg(long, default_value_t = lampshade::litho::DEFAULT_TRANSMISSION_PER_MM)]
    pub transmission_per_mm: f64,
    /// The flat map the lampshade was made with (`generate --flatten`): the photo is compared on it.
    #[arg(long, default_value_t = litho::Flattening::Paper)]
    pub flatten: litho::Flattening,
    /// Draw the shape distortion (σ1/σ2) of both flat maps, the paper's and the conformal one, side by
    /// side in place of the area-distortion panel.
    #[arg(long)]
    pub compare_flattenings: bool,
    /// Printer name for the caption.
    #[arg(long)]
    pub printer: Option<String>,
    /// Material name for the caption.
    #[arg(long)]
    pub material: Option<String>,
    /// Also write the `.goo` preview images (116 × 116 and 290 × 290) as PNGs with this path prefix.
    #[arg(long)]
    pub goo_png: Option<PathBuf>,
    /// Refuse meshes with more triangles than this.
    #[arg(long, default_value_t = 8_000_000)]
    pub max_triangles: usize,
    /// Refuse images with more pixels than this (checked from the header).
    #[arg(long, default_value_t = 100_000_000)]
    pub max_pixels: u64,
    /// The preview sheet to write (PNG, 1600 × 1280).
    #[arg(long)]
    pub out: PathBuf,
}

/// Run `lampshade preview`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let optics = Optics { tmin: args.tmin, tmax: args.tmax, transmission_per_mm: args.transmission_per_mm };
    optics.validate()?;
    for input in [Some(&args.mesh), Some(&args.surface), args.image.as_ref()].into_iter().flatten() {
        if same_file(input, &args.out) {
            bail!("{}: --out would overwrite an input", args.out.display());
        }
    }
    let opts = ReadOptions { weld_tolerance: None, max_triangles: args.max_triangles as u64 };
    let mesh = io::read_mesh_with(&args.mesh, &opts)?;
    let surface = io::read_mesh_with(&args.surface, &opts)?;
    let photo = args.image.as_ref().map(|p| image::load_gray(p, args.max_pixels)).transpose()?;
    // The unroll checks the surface (two boundary loops, manifold) and names the problem.
    let unrolled =
        litho::unroll_with(&surface, args.flatten).with_context(|| args.surface.display().to_string())?;
    // Views are taken in the paper's frame (axis +y, front +z): a CAD surface with its axis on +z is
    // turned exactly as `generate` turns it, and the lampshade with it.
    let turn = topology::check_lampshade(&surface)
        .map(|loops| litho::orient::orient(&surface, &loops).turn)
        .unwrap_or(litho::orient::AxisTurn::None);
    let turned =
        |m: &TriMesh| TriMesh::new(m.positions.iter().map(|&p| turn.apply(p)).collect(), m.triangles.clone());
    let (mesh, inner) = (turned(&mesh), turned(&unrolled.cut));
    // Both maps are taken of the same cut (the cut does not depend on the map), so one inner mesh
    // carries either set of flat coordinates.
    let other = match args.compare_flattenings {
        false => None,
        true => {
            let how = match args.flatten {
                litho::Flattening::Paper => litho::Flattening::Conformal,
                litho::Flattening::Conformal => litho::Flattening::Paper,
            };
            let u = litho::unroll_with(&surface, how).with_context(|| args.surface.display().to_string())?;
            if u.cut.triangles != unrolled.cut.triangles {
                bail!("{}: the two flat maps were taken of different cuts", args.surface.display());
            }
            Some((how, u))
        }
    };
    let rect_of = |u: &litho::Unrolled| FlatRect { size: u.size, centre: [0.0, 0.0] };
    let (this_name, other_name) =
        (args.flatten.to_string(), other.as_ref().map(|(h, _)| h.to_string()).unwrap_or_default());
    let compare: Vec<MapToCompare> = match &other {
        None => Vec::new(),
        Some((how, u)) => {
            let this = MapToCompare { name: &this_name, flat: &unrolled.flat, rect: rect_of(&unrolled) };
            let that = MapToCompare { name: &other_name, flat: &u.flat, rect: rect_of(u) };
            // The paper's map first, whichever the lampshade was made with.
            if *how == litho::Flattening::Paper {
                vec![that, this]
            } else {
                vec![this, that]
            }
        }
    };

    let name = |p: &Path| p.display().to_string();
    let labels = Labels {
        mesh: name(&args.mesh),
        surface: name(&args.surface),
        image: args.image.as_deref().map(name),
        printer: args.printer.clone(),
        material: args.material.clone(),
    };
    let p = preview::build_preview(&SheetInput {
        mesh: &mesh,
        inner: &inner,
        flat: &unrolled.flat,
        rect: Some(FlatRect { size: unrolled.size, centre: [0.0, 0.0] }),
        image: photo.as_ref(),
        controls: Default::default(),
        fitting_from: None,
        optics,
        labels: &labels,
        compare: &compare,
    });
    p.write_png(&args.out).with_context(|| format!("{}: cannot write the preview", args.out.display()))?;
    if let Some(prefix) = &args.goo_png {
        let sizes = lampshade::slice::format::Format::Goo.preview_sizes();
        let images = preview::file_previews_with_light(&mesh, &p.vertex_light, sizes);
        for (img, (side, _)) in images.into_iter().zip(sizes) {
            let path = PathBuf::from(format!("{}-{side}.png", prefix.display()));
            img.save(&path).with_context(|| format!("{}: cannot write", path.display()))?;
        }
    }

    if let Some(s) = p.unmeasured_summary() {
        eprintln!("warning: {}: {s}; drawn in magenta", args.mesh.display());
    }
    let (off, _) = p.inner_thickness.unmeasured_counts();
    if off > 0 && off == p.inner_thickness.per_vertex.len() {
        eprintln!(
            "warning: {} does not seem to be made from {}: none of its inner-surface vertices lies on the mesh",
            args.mesh.display(),
            args.surface.display()
        );
    }
    for m in &p.compared {
        println!(
            "{} map: s1/s2 median {:.3}, area ratio median {:.3}",
            m.name, m.sigma_ratio_median, m.area_ratio_median
        );
    }
    match (&p.fidelity, &photo) {
        (Some(f), _) => println!("ssim {:.2} psnr {:.1} dB", f.ssim, f.psnr_db),
        (None, Some(_)) => println!("ssim - psnr - (too little of the wall could be measured to score)"),
        (None, None) => println!("ssim - psnr - (no --image given)"),
    }
    eprintln!("{}: preview written", args.out.display());
    Ok(())
}

/// Whether two paths name the same existing file (or the same path).
fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}
