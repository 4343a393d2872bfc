//! The paper's method: cut, flatten, map, shell (Lithophane lampshade, §3.2–3.5).
//!
//! Owner: lithophane work (issue 2). `generate` is the entry point the CLI and the farm call.

pub mod cut;
pub mod flatten;
pub mod image;
pub mod laplacian;
pub mod mapping;
pub mod orient;
pub mod shell;

use crate::mesh::{intersect, topology, TriMesh};
use flatten::Distortion;
use image::GrayImage;
use mapping::Cover;
use orient::AxisTurn;
use std::time::Instant;

/// How grey maps to wall thickness.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Curve {
    /// Eq. 3.8: thickness linear in grey.
    Linear,
    /// Light let through (Beer–Lambert) linear in brightness; `transmission_per_mm` in (0, 1).
    BeerLambert {
        /// Fraction of light one millimetre of the material lets through.
        transmission_per_mm: f64,
    },
}

/// Generation settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// Minimum wall thickness in mm (brightest pixel).
    pub tmin: f64,
    /// Maximum wall thickness in mm (darkest pixel).
    pub tmax: f64,
    /// Grey-to-thickness curve.
    pub curve: Curve,
    /// Target vertex spacing in mm; `None` means about one vertex per mapped image pixel.
    pub spacing_mm: Option<f64>,
    /// Refuse surfaces (after refinement) with more triangles than this.
    pub max_triangles: usize,
    /// Run the self-intersection test on the result (adds a `verify` stage).
    pub check_self_intersections: bool,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            tmin: 1.0,
            tmax: 2.4,
            curve: Curve::Linear,
            spacing_mm: None,
            max_triangles: 4_000_000,
            check_self_intersections: true,
        }
    }
}

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum LithoError {
    /// The surface is not an open band (the message names the problem).
    #[error("{0}")]
    Topology(#[from] topology::TopologyError),
    /// Bad thickness, curve or spacing settings.
    #[error("invalid settings: {0}")]
    InvalidParams(String),
    /// The grey image is empty or holds non-finite values.
    #[error("invalid image: {0}")]
    InvalidImage(String),
    /// Past the configured size limit.
    #[error("the surface would have {triangles} triangles, over the limit of {limit}")]
    TooLarge {
        /// Triangles needed.
        triangles: usize,
        /// Configured limit.
        limit: usize,
    },
    /// The surface has no extent to flatten.
    #[error("degenerate surface: {0}")]
    Degenerate(String),
    /// The back seam could not be found or opened.
    #[error("cannot open the surface at the back: {0}")]
    Seam(String),
    /// A linear solve failed.
    #[error("linear solve failed: {0}")]
    Solve(String),
    /// Refinement failed.
    #[error("refinement failed: {0}")]
    Refine(String),
    /// Anything else.
    #[error("{0}")]
    Other(String),
}

/// Pipeline stages, in order, as reported to a progress callback.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Topology check and axis orientation.
    Check,
    /// Refinement to the mapped pixel spacing (§3.2).
    Refine,
    /// Seam at the back (§3.3.1).
    Cut,
    /// Flattening (Eq. 3.1–3.5).
    Flatten,
    /// Image mapping (Eq. 3.6–3.8).
    Map,
    /// Outer wall and closing (Eq. 3.9–3.12).
    Shell,
    /// Closedness and self-intersection checks of the result.
    Verify,
}

impl Stage {
    /// Short lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Check => "check",
            Stage::Refine => "refine",
            Stage::Cut => "cut",
            Stage::Flatten => "flatten",
            Stage::Map => "map",
            Stage::Shell => "shell",
            Stage::Verify => "verify",
        }
    }
}

/// Seconds spent in one stage.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct StageTime {
    /// Stage name (the CLI adds "read" and "write").
    pub stage: String,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// What generation measured, for `--report` JSON.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct GenerateReport {
    /// Vertices of the input surface.
    pub vertices_in: usize,
    /// Faces of the input surface.
    pub faces_in: usize,
    /// Vertices after refinement.
    pub vertices_refined: usize,
    /// Faces after refinement.
    pub faces_refined: usize,
    /// Vertices of the closed solid.
    pub vertices_out: usize,
    /// Faces of the closed solid.
    pub faces_out: usize,
    /// Target vertex spacing used for refinement, mm.
    pub spacing_mm: f64,
    /// Flat rectangle (L, D) in mm.
    pub flat_size_mm: [f64; 2],
    /// Mapped pixels per mm (Eq. 3.6).
    pub pixels_per_mm: f64,
    /// Vertices on the seam (each duplicated while flat).
    pub seam_vertices: usize,
    /// Flattening distortion.
    pub distortion: Distortion,
    /// Inverted flat triangles (0 unless the fallback also failed).
    pub flipped_triangles: usize,
    /// Thickness range used, (min, max) in mm.
    pub thickness_range_mm: [f64; 2],
    /// Enclosed volume of the solid, mm³.
    pub volume_mm3: f64,
    /// Euler characteristic of the solid (0 for a lampshade).
    pub euler_characteristic: i64,
    /// Intersecting face pairs found (up to 100), if checked.
    pub self_intersections: Option<usize>,
    /// Things the user should know.
    pub warnings: Vec<String>,
    /// Seconds per stage, in order.
    pub stage_seconds: Vec<StageTime>,
}

/// A closed, printable lampshade and what was measured on the way.
#[derive(Clone, Debug)]
pub struct Lithophane {
    /// The closed outward-oriented solid, in the input's frame. Vertices 0..n are the inner wall
    /// (the refined surface), n..2n the outer wall.
    pub mesh: TriMesh,
    /// The refined surface cut open at the seam (seam vertices duplicated), in the input's frame.
    pub inner: TriMesh,
    /// Flat 2-D coordinates of each `inner` vertex (rectangle centred at 0, +x right, +y up), mm.
    pub flat: Vec<[f64; 2]>,
    /// Wall thickness at each `inner` vertex, mm (the two copies of a seam vertex agree).
    pub thickness: Vec<f64>,
    /// `mesh` inner-wall vertex of each `inner` vertex.
    pub inner_to_mesh: Vec<u32>,
    /// Flat rectangle (L, D), mm.
    pub flat_size: [f64; 2],
    /// How the image lies over the flat rectangle.
    pub cover: Cover,
    /// Axis turn applied for processing (undone on the output).
    pub turn: AxisTurn,
    /// Counts, distortion, timings, warnings.
    pub report: GenerateReport,
}

/// A surface cut and flattened without an image (for previews).
#[derive(Clone, Debug)]
pub struct Unrolled {
    /// The surface opened at the seam, in the input's frame (seam vertices duplicated at the end).
    pub cut: TriMesh,
    /// Input-surface vertex of each `cut` vertex.
    pub original: Vec<u32>,
    /// Flat 2-D coordinates per `cut` vertex, mm.
    pub flat: Vec<[f64; 2]>,
    /// Flat rectangle (L, D), mm.
    pub size: [f64; 2],
    /// Distortion of the flat map.
    pub distortion: Distortion,
    /// Inverted flat triangles.
    pub flipped: usize,
    /// Notes such as an axis turn.
    pub warnings: Vec<String>,
}

fn validate(params: &Params) -> Result<(), LithoError> {
    let bad = |m: String| Err(LithoError::InvalidParams(m));
    if !(params.tmin.is_finite() && params.tmin > 0.0) {
        return bad(format!("tmin must be a positive number of mm, got {}", params.tmin));
    }
    if !(params.tmax.is_finite() && params.tmax >= params.tmin) {
        return bad(format!("tmax ({}) must be at least tmin ({})", params.tmax, params.tmin));
    }
    if let Curve::BeerLambert { transmission_per_mm: t } = params.curve {
        if !(t > 0.0 && t < 1.0) {
            return bad(format!("transmission per mm must be between 0 and 1 (exclusive), got {t}"));
        }
    }
    if let Some(s) = params.spacing_mm {
        if !(s.is_finite() && s > 0.0) {
            return bad(format!("spacing must be a positive number of mm, got {s}"));
        }
    }
    Ok(())
}

/// Length of a closed loop in x–z (Eq. 3.2 on a whole loop).
fn loop_length_xz(mesh: &TriMesh, lp: &[u32]) -> f64 {
    (0..lp.len())
        .map(|i| {
            let a = mesh.positions[lp[i] as usize];
            let b = mesh.positions[lp[(i + 1) % lp.len()] as usize];
            ((b[0] - a[0]).powi(2) + (b[2] - a[2]).powi(2)).sqrt()
        })
        .sum()
}

/// The refined surface (swap point for `mesh::refine::refine_to_spacing`, owned by the refinement work,
/// which is not in this branch yet: until then the surface is used as it is).
fn refine_surface(mesh: &TriMesh, spacing_mm: f64, max_triangles: usize) -> Result<TriMesh, LithoError> {
    let _ = spacing_mm;
    if mesh.face_count() > max_triangles {
        return Err(LithoError::TooLarge { triangles: mesh.face_count(), limit: max_triangles });
    }
    Ok(mesh.clone())
}

/// Loops of a checked band ordered (bottom, top) by centroid height.
fn bottom_top(mesh: &TriMesh, loops: [Vec<u32>; 2]) -> (Vec<u32>, Vec<u32>) {
    let [a, b] = loops;
    let (ca, cb) = cut::loop_centroids(mesh, &a, &b);
    if ca[1] <= cb[1] {
        (a, b)
    } else {
        (b, a)
    }
}

/// Turn an open lampshade surface and a grey image into a closed lithophane shell.
pub fn generate(surface: &TriMesh, image: &GrayImage, params: &Params) -> Result<Lithophane, LithoError> {
    generate_with(surface, image, params, &mut |_| {})
}

/// [`generate`], calling `progress` as each stage starts.
pub fn generate_with(
    surface: &TriMesh,
    image: &GrayImage,
    params: &Params,
    progress: &mut dyn FnMut(Stage),
) -> Result<Lithophane, LithoError> {
    let mut times: Vec<StageTime> = Vec::new();
    let mut clock = Instant::now();
    let mut stage = |s: Stage, times: &mut Vec<StageTime>, prev: Option<Stage>, clock: &mut Instant| {
        if let Some(p) = prev {
            times.push(StageTime { stage: p.name().into(), seconds: clock.elapsed().as_secs_f64() });
        }
        *clock = Instant::now();
        progress(s);
    };

    stage(Stage::Check, &mut times, None, &mut clock);
    validate(params)?;
    let (gmin, gmax) = mapping::grey_range(image)?;
    if surface.face_count() > params.max_triangles {
        return Err(LithoError::TooLarge { triangles: surface.face_count(), limit: params.max_triangles });
    }
    let loops = topology::check_lampshade(surface)?;
    let oriented = orient::orient(surface, &loops);
    let mut warnings: Vec<String> = oriented.turn.warning().into_iter().collect();
    if oriented.flipped {
        warnings.push("surface normals pointed toward the axis; faces were flipped".into());
    }

    stage(Stage::Refine, &mut times, Some(Stage::Check), &mut clock);
    // Eq. 3.6 with L, D estimated before flattening: mean loop length, and the back seam's length.
    let m0 = &oriented.mesh;
    let l_est = (loop_length_xz(m0, &oriented.bottom) + loop_length_xz(m0, &oriented.top)) / 2.0;
    let seam0 = cut::seam_path(m0, &oriented.bottom, &oriented.top)?;
    let d_est: f64 = seam0
        .windows(2)
        .map(|w| {
            let (a, b) = (m0.positions[w[0] as usize], m0.positions[w[1] as usize]);
            ((b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt()
        })
        .sum();
    if !(l_est > 0.0 && d_est > 0.0) {
        return Err(LithoError::Degenerate("the surface has zero width or height".into()));
    }
    let alpha_est = (image.width as f64 / l_est).min(image.height as f64 / d_est);
    let spacing = params.spacing_mm.unwrap_or(1.0 / alpha_est);
    let refined = refine_surface(m0, spacing, params.max_triangles)?;
    let unchanged = refined.vertex_count() == m0.vertex_count() && refined.triangles == m0.triangles;
    let (bottom, top) = if unchanged {
        (oriented.bottom.clone(), oriented.top.clone())
    } else {
        bottom_top(&refined, topology::check_lampshade(&refined)?)
    };

    stage(Stage::Cut, &mut times, Some(Stage::Refine), &mut clock);
    let path = if unchanged { seam0 } else { cut::seam_path(&refined, &bottom, &top)? };
    let cut = cut::cut_along(&refined, &path)?;

    stage(Stage::Flatten, &mut times, Some(Stage::Cut), &mut clock);
    let weights = laplacian::cotangent_weights(&refined);
    let pattern = laplacian::Pattern::new(&weights, &refined.positions)?;
    let (flat, system) = flatten::flatten(&cut, &refined, &weights, &pattern, &bottom, &top)?;
    if flat.fallback {
        warnings.push(format!(
            "the paper's flattening inverted triangles; used a fixed-boundary harmonic map ({} inverted)",
            flat.flipped
        ));
    } else if flat.flipped > 0 {
        warnings.push(format!("{} flat triangles are inverted", flat.flipped));
    }

    stage(Stage::Map, &mut times, Some(Stage::Flatten), &mut clock);
    let cover = Cover::fit(image.width, image.height, flat.size);
    let curve = mapping::ThicknessCurve::new(params, gmin, gmax);
    let mut thickness = mapping::thickness_map(&flat.uv, image, &cover, &curve);
    // The two copies of a seam vertex take one thickness, so the outer wall closes without a step.
    for (&l, &r) in cut.left.iter().zip(&cut.right) {
        let t = 0.5 * (thickness[l as usize] + thickness[r as usize]);
        thickness[l as usize] = t;
        thickness[r as usize] = t;
    }
    let mut surface_thickness = vec![0.0; refined.vertex_count()];
    for (c, &o) in cut.original.iter().enumerate() {
        surface_thickness[o as usize] = thickness[c];
    }

    stage(Stage::Shell, &mut times, Some(Stage::Map), &mut clock);
    let outer = shell::outer_wall(&refined, &surface_thickness, &system, &[&bottom, &top]);
    drop(system);
    if outer.normal_fallbacks > 0 {
        warnings.push(format!(
            "{} outer vertices used the surface normal because the reconstructed direction leaned inward",
            outer.normal_fallbacks
        ));
    }
    // The loops follow the faces' orientation, so consecutive loop vertices are the boundary edges a→b.
    let boundary: Vec<[u32; 2]> = [&bottom, &top]
        .iter()
        .flat_map(|lp| (0..lp.len()).map(move |i| [lp[i], lp[(i + 1) % lp.len()]]))
        .collect();
    let mut solid = shell::close(&refined, &outer.positions, &boundary);
    let turn = oriented.turn;
    for p in &mut solid.positions {
        *p = turn.invert(*p);
    }
    let mut inner = cut.mesh.clone();
    for p in &mut inner.positions {
        *p = turn.invert(*p);
    }

    stage(Stage::Verify, &mut times, Some(Stage::Shell), &mut clock);
    let edges = topology::edge_report(&solid);
    if !edges.is_closed_manifold() {
        warnings.push(format!(
            "the solid is not closed: {} boundary, {} non-manifold, {} misoriented edges",
            edges.boundary_edges.len(),
            edges.nonmanifold_edges.len(),
            edges.misoriented_edges.len()
        ));
    }
    let euler = topology::euler_with_report(&solid, &edges);
    let volume = solid.signed_volume();
    let self_intersections = if params.check_self_intersections {
        let k = intersect::self_intersections(&solid, 100).len();
        if k > 0 {
            warnings.push(format!(
                "the solid intersects itself ({k}{} face pairs)",
                if k == 100 { "+" } else { "" }
            ));
        }
        Some(k)
    } else {
        None
    };
    times.push(StageTime { stage: Stage::Verify.name().into(), seconds: clock.elapsed().as_secs_f64() });

    let (tlo, thi) =
        thickness.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| (a.min(t), b.max(t)));
    let report = GenerateReport {
        vertices_in: surface.vertex_count(),
        faces_in: surface.face_count(),
        vertices_refined: refined.vertex_count(),
        faces_refined: refined.face_count(),
        vertices_out: solid.vertex_count(),
        faces_out: solid.face_count(),
        spacing_mm: spacing,
        flat_size_mm: flat.size,
        pixels_per_mm: cover.alpha,
        seam_vertices: cut.left.len(),
        distortion: flat.distortion,
        flipped_triangles: flat.flipped,
        thickness_range_mm: [tlo, thi],
        volume_mm3: volume,
        euler_characteristic: euler,
        self_intersections,
        warnings,
        stage_seconds: times,
    };
    let inner_to_mesh = cut.original.clone();
    Ok(Lithophane {
        mesh: solid,
        inner,
        flat: flat.uv,
        thickness,
        inner_to_mesh,
        flat_size: flat.size,
        cover,
        turn,
        report,
    })
}

/// Cut and flatten `surface` (no refinement, no image): for previews of the flat map.
pub fn unroll(surface: &TriMesh) -> Result<Unrolled, LithoError> {
    let loops = topology::check_lampshade(surface)?;
    let oriented = orient::orient(surface, &loops);
    let mut warnings: Vec<String> = oriented.turn.warning().into_iter().collect();
    let m = &oriented.mesh;
    let path = cut::seam_path(m, &oriented.bottom, &oriented.top)?;
    let cut = cut::cut_along(m, &path)?;
    let weights = laplacian::cotangent_weights(m);
    let pattern = laplacian::Pattern::new(&weights, &m.positions)?;
    let (flat, _) = flatten::flatten(&cut, m, &weights, &pattern, &oriented.bottom, &oriented.top)?;
    if flat.fallback {
        warnings.push("the paper's flattening inverted triangles; used a fixed-boundary harmonic map".into());
    }
    let mut cut_mesh = cut.mesh;
    for p in &mut cut_mesh.positions {
        *p = oriented.turn.invert(*p);
    }
    let original = cut.original.iter().map(|&o| oriented.source_vertex[o as usize]).collect();
    // Triangles keep the input's indices only when no vertex was dropped; map them back too.
    Ok(Unrolled {
        cut: cut_mesh,
        original,
        flat: flat.uv,
        size: flat.size,
        distortion: flat.distortion,
        flipped: flat.flipped,
        warnings,
    })
}
