//! `lampshade surface`: make an open lampshade surface without CAD.

use anyhow::{bail, Context};
use lampshade::mesh::{io, shapes, TriMesh};
use std::path::{Path, PathBuf};

/// Which surface to make.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// Open cylinder of `--radius` and `--height`.
    Cylinder,
    /// Cone frustum from `--radius` (bottom) to `--radius-top`.
    Cone,
    /// Zone of a sphere of `--radius`, `--height` tall, centred on the equator.
    Sphere,
    /// Bulged vase of base `--radius` and `--height`.
    Vase,
    /// Revolve the (radius, height) points of `--profile` or `--profile-file`.
    Profile,
    /// A non-rotational band (twisted three-lobed ellipse) for testing.
    Freeform,
    /// Pendant drum: a cylinder with a flat ring `--ring-width` wide at its top.
    Drum,
    /// Bell: flared at the bottom (`--radius`), narrowing to 0.4 × radius at the top.
    Bell,
    /// Panelled prism: `--sides` flat panels (5 to 12) on a circle of `--radius`.
    Prism,
}

/// Which axis the shade stands on in the written file.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// The paper's convention: axis +y, front +z.
    Y,
    /// CAD convention: axis +z, front −y.
    Z,
}

/// Arguments of `lampshade surface`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Shape to make.
    #[arg(long, value_enum)]
    pub shape: Shape,
    /// Radius in mm (bottom radius for a cone, base radius for a vase, sphere radius).
    #[arg(long, default_value_t = 50.0)]
    pub radius: f64,
    /// Top radius of a cone in mm (default: 0.6 × radius).
    #[arg(long)]
    pub radius_top: Option<f64>,
    /// Height in mm (the zone's height for a sphere).
    #[arg(long, default_value_t = 120.0)]
    pub height: f64,
    /// Columns around the axis.
    #[arg(long, default_value_t = 128)]
    pub segments: usize,
    /// Rows from bottom to top (per profile span for `profile`).
    #[arg(long, default_value_t = 32)]
    pub rows: usize,
    /// Profile points "r,h;r,h;…" in mm, bottom to top (for `--shape profile`).
    #[arg(long, conflicts_with = "profile_file")]
    pub profile: Option<String>,
    /// File of profile points, one "r,h" or "r h" per line, '#' comments (for `--shape profile`).
    #[arg(long)]
    pub profile_file: Option<PathBuf>,
    /// Width of a drum's top ring in mm (default: 0.3 × radius).
    #[arg(long)]
    pub ring_width: Option<f64>,
    /// Panels of a prism, 5 to 12.
    #[arg(long, default_value_t = 6)]
    pub sides: usize,
    /// Axis of the written shade.
    #[arg(long, value_enum, default_value = "y")]
    pub axis: Axis,
    /// Output STL (binary).
    #[arg(long)]
    pub out: PathBuf,
}

/// Run `lampshade surface`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mesh = make_surface(&args)?;
    io::write_stl(&args.out, &mesh)?;
    println!(
        "{}: {:?} surface, {} vertices, {} triangles, axis +{}",
        args.out.display(),
        args.shape,
        mesh.vertex_count(),
        mesh.face_count(),
        if args.axis == Axis::Y { "y" } else { "z" }
    );
    Ok(())
}

/// The surface the arguments describe, in the requested axis convention.
pub fn make_surface(args: &Args) -> anyhow::Result<TriMesh> {
    let positive = |name: &str, v: f64| -> anyhow::Result<()> {
        if !(v.is_finite() && v > 0.0) {
            bail!("--{name} must be a positive length in mm, got {v}");
        }
        Ok(())
    };
    if args.segments < 3 {
        bail!("--segments must be at least 3, got {}", args.segments);
    }
    if args.rows < 1 {
        bail!("--rows must be at least 1");
    }
    // Keep `surface` itself from making meshes nobody can process.
    if (args.segments as u64) * (args.rows as u64) > 10_000_000 {
        bail!("--segments × --rows = {} quads is too many (limit 10 000 000)", args.segments * args.rows);
    }
    let (r, h, n, rows) = (args.radius, args.height, args.segments, args.rows);
    let mut mesh = match args.shape {
        Shape::Cylinder => {
            positive("radius", r)?;
            positive("height", h)?;
            shapes::cylinder(r, h, n, rows)
        }
        Shape::Cone => {
            let top = args.radius_top.unwrap_or(0.6 * r);
            positive("radius", r)?;
            positive("radius-top", top)?;
            positive("height", h)?;
            shapes::cone(r, top, h, n, rows)
        }
        Shape::Sphere => {
            positive("radius", r)?;
            positive("height", h)?;
            if h >= 2.0 * r {
                bail!("--height {h} must be less than the sphere's diameter {} to leave open ends", 2.0 * r);
            }
            shapes::sphere_zone(r, -h / 2.0, h / 2.0, n, rows)
        }
        Shape::Vase => {
            positive("radius", r)?;
            positive("height", h)?;
            shapes::vase(r, h, n, rows)
        }
        Shape::Freeform => {
            positive("radius", r)?;
            positive("height", h)?;
            shapes::freeform(r, h, n, rows)
        }
        Shape::Drum => {
            positive("radius", r)?;
            positive("height", h)?;
            let w = args.ring_width.unwrap_or(0.3 * r);
            if !(w.is_finite() && w > 0.0 && w < r) {
                bail!("--ring-width must be between 0 and the radius {r} mm, got {w}");
            }
            shapes::drum(r, h, w, n, rows)
        }
        Shape::Bell => {
            positive("radius", r)?;
            positive("height", h)?;
            shapes::bell(r, h, n, rows)
        }
        Shape::Prism => {
            positive("radius", r)?;
            positive("height", h)?;
            if !(5..=12).contains(&args.sides) {
                bail!("--sides must be 5 to 12, got {}", args.sides);
            }
            shapes::prism(r, h, args.sides, n, rows)
        }
        Shape::Profile => {
            let points = match (&args.profile, &args.profile_file) {
                (Some(s), _) => parse_profile(s, ';').context("--profile")?,
                (None, Some(p)) => read_profile_file(p)?,
                (None, None) => bail!("--shape profile needs --profile \"r,h;r,h;…\" or --profile-file"),
            };
            shapes::revolve(&points, n, rows)
        }
    };
    if args.axis == Axis::Z {
        // Rotate +90° about x: the axis +y goes to +z and the front +z to −y (a CAD front view).
        for p in &mut mesh.positions {
            *p = [p[0], -p[2], p[1]];
        }
    }
    Ok(mesh)
}

fn read_profile_file(path: &Path) -> anyhow::Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let joined: Vec<&str> =
        text.lines().map(|l| l.split('#').next().unwrap_or("").trim()).filter(|l| !l.is_empty()).collect();
    parse_profile(&joined.join(";"), ';').with_context(|| format!("{}", path.display()))
}

/// Parse "r,h;r,h;…" (or "r h") into points, checking they make an open band.
fn parse_profile(s: &str, sep: char) -> anyhow::Result<Vec<(f64, f64)>> {
    let mut points = Vec::new();
    for (i, item) in s.split(sep).map(str::trim).filter(|t| !t.is_empty()).enumerate() {
        let nums: Vec<&str> =
            item.split(|c: char| c == ',' || c.is_whitespace()).filter(|t| !t.is_empty()).collect();
        let parsed: Option<Vec<f64>> = nums.iter().map(|t| t.parse::<f64>().ok()).collect();
        match parsed.as_deref() {
            Some([r, h]) if r.is_finite() && h.is_finite() => points.push((*r, *h)),
            _ => bail!("point {} {item:?} is not \"radius,height\" in mm", i + 1),
        }
    }
    if points.len() < 2 {
        bail!("a profile needs at least two (radius, height) points, got {}", points.len());
    }
    if let Some((i, p)) = points.iter().enumerate().find(|(_, p)| p.0 <= 0.0) {
        bail!("point {} has radius {}: every radius must be positive (the band must stay open)", i + 1, p.0);
    }
    let rising = points[1].1 > points[0].1;
    for (i, w) in points.windows(2).enumerate() {
        if (w[1].1 > w[0].1) != rising || w[1].1 == w[0].1 {
            bail!(
                "heights must rise (or fall) strictly from point to point; points {} and {} do not",
                i + 1,
                i + 2
            );
        }
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_parsing_accepts_both_separators_and_rejects_bad_bands() {
        assert_eq!(
            parse_profile("40,0; 50,60 ;35 120", ';').unwrap(),
            vec![(40.0, 0.0), (50.0, 60.0), (35.0, 120.0)]
        );
        assert!(parse_profile("40,0", ';').is_err());
        assert!(parse_profile("40,0;0,10", ';').is_err());
        assert!(parse_profile("40,0;30,10;30,5", ';').is_err());
        assert!(parse_profile("40,0;x,10", ';').is_err());
    }
}
