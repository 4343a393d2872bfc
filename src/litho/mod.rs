//! The paper's method: cut, flatten, map, shell (Lithophane lampshade, §3.2–3.5).
//!
//! Owner: lithophane work (issue 2). `generate` is the entry point the CLI and the farm call.

/// `as_str`, `FromStr` (errors name the known words) and `Display` for a setting enum, from one
/// table of its words: `setting_words!(Fit, "fit", { Cover => "cover", Contain => "contain" });`.
macro_rules! setting_words {
    ($ty:ident, $what:literal, { $($variant:ident => $word:literal),+ $(,)? }) => {
        impl $ty {
            /// The name used on the command line and in settings files.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($ty::$variant => $word),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = $crate::litho::SettingError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($word => Ok($ty::$variant),)+
                    _ => Err($crate::litho::SettingError(format!(
                        concat!("unknown ", $what, " `{}` (known: {})"),
                        s,
                        [$($word),+].join(", ")
                    ))),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    };
}

pub mod cut;
pub mod fitting;
pub mod flatten;
pub mod grid;
pub mod image;
pub mod laplacian;
pub mod mapping;
pub mod orient;
pub mod shell;

use crate::mesh::{intersect, topology, TriMesh};
use flatten::Distortion;
pub use flatten::Flattening;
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

/// Thinnest wall in mm (the brightest pixel) unless a job says otherwise: the one default.
pub const DEFAULT_TMIN_MM: f64 = 1.0;
/// Thickest wall in mm (the darkest pixel) unless a job says otherwise.
pub const DEFAULT_TMAX_MM: f64 = 2.4;
/// Fraction of light 1 mm of a typical white resin lets through (Beer–Lambert curve, previews).
pub const DEFAULT_TRANSMISSION_PER_MM: f64 = 0.5;

/// Default floor of the vertex spacing, mm.
pub const DEFAULT_MIN_SPACING_MM: f64 = 0.2;

/// Generation settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// Minimum wall thickness in mm (brightest pixel).
    pub tmin: f64,
    /// Maximum wall thickness in mm (darkest pixel).
    pub tmax: f64,
    /// Grey-to-thickness curve.
    pub curve: Curve,
    /// Target vertex spacing in mm; `None` means one vertex per mapped image pixel, but no closer
    /// than `min_spacing_mm`.
    pub spacing_mm: Option<f64>,
    /// Physical floor of the vertex spacing in mm: light scatters in a 1–2.4 mm wall, so finer
    /// detail cannot show; a photo with more pixels is area-averaged down to this grid.
    pub min_spacing_mm: f64,
    /// Refuse surfaces (as read, and the output's walls) with more triangles than this.
    pub max_triangles: usize,
    /// Run the self-intersection test on the result (adds a `verify` stage).
    pub check_self_intersections: bool,
    /// The flat map: the paper's (default) or the angle-preserving one.
    pub flatten: Flattening,
    /// A socket fitting joined to one rim, if any.
    pub fitting: Option<fitting::FittingSpec>,
    /// A flat foot ring on a rim (the fitting's other rim), if any.
    pub brim: Option<fitting::BrimSpec>,
    /// What the photo's grey goes through before Eq. 3.8: tone, fit and a plain border.
    pub image: mapping::ImageControls,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            tmin: DEFAULT_TMIN_MM,
            tmax: DEFAULT_TMAX_MM,
            curve: Curve::Linear,
            spacing_mm: None,
            min_spacing_mm: DEFAULT_MIN_SPACING_MM,
            max_triangles: 4_000_000,
            check_self_intersections: true,
            flatten: Flattening::Paper,
            fitting: None,
            brim: None,
            image: mapping::ImageControls::default(),
        }
    }
}

/// Why generation failed.
#[derive(Debug, thiserror::Error)]
pub enum LithoError {
    /// The surface is not an open band (the message names the problem).
    #[error(transparent)]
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
    /// The built wall is not as thick as mapped, measured along the inner wall's normal.
    #[error(
        "the wall misses its mapped thickness by up to {:.1} % ({} of {} samples unmeasured), more than the bound of {:.1} %; worst at {}",
        .0.worst_relative * 100.0, .0.unmeasured, .0.samples, .0.bound_relative * 100.0, .0.worst_place()
    )]
    WallError(shell::WallError),
    /// Anything else.
    #[error("{0}")]
    Other(String),
}

/// A setting, given in words, that cannot be used: which and why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct SettingError(pub String);

/// Pipeline stages, in order, as reported to a progress callback.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Topology check and axis orientation.
    Check,
    /// A coarser copy of a dense surface to flatten (§3.2 in reverse: the grid sets the output's size).
    Simplify,
    /// Seam at the back (§3.3.1).
    Cut,
    /// Flattening (Eq. 3.1–3.5).
    Flatten,
    /// The output grid lifted onto the surface, and image mapping (Eq. 3.6–3.8).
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
            Stage::Simplify => "simplify",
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
    /// Vertices of the surface copy that was flattened (the input, or a simplified copy if dense).
    pub vertices_flattened: usize,
    /// Faces of the surface copy that was flattened.
    pub faces_flattened: usize,
    /// The output grid: vertices around and up one wall, and its flat cell.
    pub grid: grid::GridSize,
    /// Vertices of one wall (the grid lifted onto the surface).
    pub vertices_wall: usize,
    /// Faces of one wall.
    pub faces_wall: usize,
    /// Vertices of the closed solid.
    pub vertices_out: usize,
    /// Faces of the closed solid.
    pub faces_out: usize,
    /// Vertex spacing asked of the grid, mm: the mapped pixel, the floor, or `--spacing`.
    pub spacing_mm: f64,
    /// Size of one mapped image pixel on the flat rectangle, mm.
    pub pixel_mm: f64,
    /// The spacing floor in force, mm.
    pub min_spacing_mm: f64,
    /// Image pixels averaged into one grid cell (1 when the photo is no finer than the grid).
    pub pixels_per_cell: f64,
    /// Flat rectangle (L, D) in mm.
    pub flat_size_mm: [f64; 2],
    /// Mapped pixels per mm (Eq. 3.6).
    pub pixels_per_mm: f64,
    /// Vertices on the seam (each duplicated while flat).
    pub seam_vertices: usize,
    /// Which flat map was used.
    pub flattening: Flattening,
    /// Flattening distortion.
    pub distortion: Distortion,
    /// Inverted flat triangles (0 unless the fallback also failed).
    pub flipped_triangles: usize,
    /// Thickness range used, (min, max) in mm.
    pub thickness_range_mm: [f64; 2],
    /// Outer vertices placed along the Poisson direction (Eq. 3.11) where the normal offset folded.
    pub poisson_vertices: usize,
    /// The wall measured along the inner normal against the mapped thickness.
    pub wall_error: shell::WallError,
    /// Enclosed volume of the solid, mm³.
    pub volume_mm3: f64,
    /// Euler characteristic of the solid (0 for a lampshade).
    pub euler_characteristic: i64,
    /// Intersecting face pairs found (up to 100), if checked.
    pub self_intersections: Option<usize>,
    /// The socket fitting built onto a rim, if asked for.
    pub fitting: Option<fitting::FittingReport>,
    /// The rim to stand on the build plate (see [`plate_rim`]).
    pub plate_rim: fitting::Rim,
    /// Image controls applied before Eq. 3.8.
    pub image_controls: mapping::ImageControls,
    /// Things the user should know.
    pub warnings: Vec<String>,
    /// Seconds per stage, in order.
    pub stage_seconds: Vec<StageTime>,
}

/// A closed, printable lampshade and what was measured on the way.
#[derive(Clone, Debug)]
pub struct Lithophane {
    /// The closed outward-oriented solid, in the input's frame. Vertices 0..n are the inner wall
    /// (the grid lifted onto the input surface), n..2n the outer wall.
    pub mesh: TriMesh,
    /// The inner wall cut open at the seam (seam column duplicated), in the input's frame.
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
    if !(params.min_spacing_mm.is_finite() && params.min_spacing_mm > 0.0) {
        return bad(format!(
            "the spacing floor must be a positive number of mm, got {}",
            params.min_spacing_mm
        ));
    }
    if let Some(s) = params.spacing_mm {
        if !(s.is_finite() && s > 0.0) {
            return bad(format!("spacing must be a positive number of mm, got {s}"));
        }
    }
    if let Some(f) = &params.fitting {
        f.validate().map_err(|e| LithoError::InvalidParams(e.0))?;
    }
    if let Some(b) = &params.brim {
        b.validate().map_err(|e| LithoError::InvalidParams(e.0))?;
        if params.fitting.is_some_and(|f| f.rim == b.rim) {
            return bad(format!("the brim and the fitting are both on the {} rim", b.rim));
        }
    }
    params.image.validate().map_err(|e| LithoError::InvalidParams(e.0))?;
    Ok(())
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

/// The rim to stand on the build plate: the fitting's (its flat spider prints first), else the
/// brim's (a flat ring), else the bottom.
pub fn plate_rim(params: &Params) -> fitting::Rim {
    params.fitting.map(|f| f.rim).or(params.brim.map(|b| b.rim)).unwrap_or(fitting::Rim::Bottom)
}

/// Surfaces with more faces than this are flattened through a simplified copy: the flat map only
/// has to be accurate at the grid's scale, and the paper's solves grow faster than linearly.
pub const FLATTEN_MAX_FACES: usize = 150_000;

/// Turn an open lampshade surface and a grey image into a closed lithophane shell.
pub fn generate(surface: &TriMesh, image: &GrayImage, params: &Params) -> Result<Lithophane, LithoError> {
    generate_with(surface, image, params, &mut |_| {})
}

/// [`generate`], calling `progress` as each stage starts. A surface given by value is worked on in
/// place instead of copied.
pub fn generate_with<'a>(
    surface: impl Into<std::borrow::Cow<'a, TriMesh>>,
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
    let surface = surface.into();
    let (vertices_in, faces_in) = (surface.vertex_count(), surface.face_count());
    if surface.face_count() > params.max_triangles {
        return Err(LithoError::TooLarge { triangles: surface.face_count(), limit: params.max_triangles });
    }
    // An exporter's face order (edit order, shuffled) makes every pass below jump through memory:
    // work on a copy numbered for locality, and tell errors in the input's ids.
    let (work, vertex_from) = match crate::mesh::reorder::local_order(&surface) {
        Some(r) => {
            drop(surface);
            (std::borrow::Cow::Owned(r.mesh), Some(r.vertex_from))
        }
        None => (surface, None),
    };
    let loops = topology::check_lampshade(&work).map_err(|e| match &vertex_from {
        Some(from) => e.renumbered(from),
        None => e,
    })?;
    drop(vertex_from);
    let oriented = orient::orient(work, &loops);
    let mut warnings: Vec<String> = oriented.turn.warning().into_iter().collect();
    if oriented.flipped {
        warnings.push("surface normals pointed toward the axis; faces were flipped".into());
    }

    stage(Stage::Simplify, &mut times, Some(Stage::Check), &mut clock);
    let simplified = if oriented.mesh.face_count() > FLATTEN_MAX_FACES {
        crate::mesh::simplify::simplify_band(
            &oriented.mesh,
            [&oriented.bottom, &oriented.top],
            FLATTEN_MAX_FACES,
        )
    } else {
        None
    };
    let (m0, bottom, top) = match &simplified {
        Some(s) => {
            let (b, t) = bottom_top(&s.mesh, s.loops.clone());
            (&s.mesh, b, t)
        }
        None => (&oriented.mesh, oriented.bottom.clone(), oriented.top.clone()),
    };

    stage(Stage::Cut, &mut times, Some(Stage::Simplify), &mut clock);
    let path = cut::seam_path(m0, &bottom, &top)?;
    let cut = cut::cut_along(m0, &path)?;

    stage(Stage::Flatten, &mut times, Some(Stage::Cut), &mut clock);
    let weights = laplacian::cotangent_weights(m0);
    let pattern = laplacian::Pattern::new(&weights, &m0.positions)?;
    let mut flattened = (m0.vertex_count(), m0.face_count());
    let (flat, cut) = match params.flatten {
        // A vertex-clustered copy has obtuse faces whose clamped cotangents are not conformal:
        // flatten a regular grid laid on it instead (its faces are near-Delaunay).
        Flattening::Conformal if simplified.is_some() => {
            let (flat, grid_cut) = conformal_through_grid(&cut, m0, &weights, &pattern, &bottom, &top)?;
            // The grid's vertices, its seam copies not counted twice.
            flattened = (grid_cut.mesh.vertex_count() - grid_cut.right.len(), grid_cut.mesh.face_count());
            (flat, grid_cut)
        }
        how => (flatten::flat_map(how, &cut, m0, &weights, &pattern, &bottom, &top)?, cut),
    };
    if flat.fallback && params.flatten == Flattening::Paper {
        warnings.push(format!(
            "the paper's flattening inverted triangles; used a periodic harmonic map with the rims fixed ({} inverted)",
            flat.flipped
        ));
    } else if flat.flipped > 0 {
        warnings.push(format!("{} flat triangles are inverted", flat.flipped));
    }

    stage(Stage::Map, &mut times, Some(Stage::Flatten), &mut clock);
    // Eq. 3.6 on the flat rectangle; the grid follows the mapped pixels down to the physical floor.
    let cover = Cover::fit_as(params.image.fit, image.width, image.height, flat.size);
    let pixel_mm = cover.pixel_mm();
    let spacing = params.spacing_mm.unwrap_or(pixel_mm.max(params.min_spacing_mm));
    let grid = grid::GridSize::for_spacing(flat.size, spacing);
    if grid.triangles() > params.max_triangles {
        return Err(LithoError::TooLarge { triangles: grid.triangles(), limit: params.max_triangles });
    }
    let band = grid::lift(&cut.mesh, &flat.uv, flat.size, &grid)?;
    drop(cut);
    let curve = mapping::ThicknessCurve::new(params, gmin, gmax);
    let means = mapping::AreaMean::new(image);
    // Each vertex takes the mean grey of its own cell (Eq. 3.7 over an area, then Eq. 3.8); the border
    // and, for a contained photo, the margin beside it are plain.
    let cell_px = grid.cell_mm.map(|c| c * cover.alpha);
    let plain = curve.plain(params.image.plain);
    let border = params.image.border_mm;
    let thickness: Vec<f64> = (0..grid.vertices())
        .map(|k| {
            let (i, j) = (k % grid.cols, k / grid.cols);
            let at = grid.flat(flat.size, i, j);
            let px = cover.pixel(at);
            if at[1].abs() > flat.size[1] / 2.0 - border || !cover.holds(px) {
                plain
            } else {
                curve.thickness(means.box_mean(px, cell_px))
            }
        })
        .collect();
    drop(means);

    stage(Stage::Shell, &mut times, Some(Stage::Map), &mut clock);
    let outer = shell::outer_wall(&band.mesh, &thickness, &[&band.bottom, &band.top])?;
    if outer.poisson_vertices > 0 {
        warnings.push(format!(
            "{} outer vertices follow the Poisson direction (Eq. 3.11) where the normal offset would fold",
            outer.poisson_vertices
        ));
    }
    let wall_error = shell::wall_error(&band.mesh, &outer, &thickness, &grid);
    if wall_error.unmeasured > 0 || wall_error.worst_relative > wall_error.bound_relative {
        return Err(LithoError::WallError(wall_error));
    }
    // The loops follow the faces' orientation, so consecutive loop vertices are the boundary edges a→b.
    let boundary: Vec<[u32; 2]> = [&band.bottom, &band.top]
        .iter()
        .flat_map(|lp| (0..lp.len()).map(move |i| [lp[i], lp[(i + 1) % lp.len()]]))
        .collect();
    let loop_of = |rim: fitting::Rim| match rim {
        fitting::Rim::Top => &band.top,
        fitting::Rim::Bottom => &band.bottom,
    };
    // A rim that carries a fitting or a brim is left open for it; the others get the rim strip.
    let mut kept = vec![true; band.mesh.vertex_count()];
    for rim in params.fitting.map(|f| f.rim).into_iter().chain(params.brim.map(|b| b.rim)) {
        for &v in loop_of(rim) {
            kept[v as usize] = false;
        }
    }
    let strips: Vec<[u32; 2]> = boundary.into_iter().filter(|e| kept[e[0] as usize]).collect();
    let mut solid = shell::close(&band.mesh, &outer.positions, &strips);
    let n_band = band.mesh.vertex_count() as u32;
    let fitting_report = match params.fitting {
        Some(spec) => Some(fitting::attach(&mut solid, loop_of(spec.rim), n_band, &spec)?),
        None => None,
    };
    if let Some(b) = params.brim {
        fitting::attach_brim(&mut solid, loop_of(b.rim), n_band, &b)?;
    }
    let turn = oriented.turn;
    for p in &mut solid.positions {
        *p = turn.invert(*p);
    }
    let (mut inner, flat_uv, inner_to_mesh) = grid::opened(&band.mesh, flat.size, &grid);
    for p in &mut inner.positions {
        *p = turn.invert(*p);
    }
    let inner_thickness: Vec<f64> = inner_to_mesh.iter().map(|&v| thickness[v as usize]).collect();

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
        vertices_in,
        faces_in,
        vertices_flattened: flattened.0,
        faces_flattened: flattened.1,
        grid,
        vertices_wall: band.mesh.vertex_count(),
        faces_wall: band.mesh.face_count(),
        vertices_out: solid.vertex_count(),
        faces_out: solid.face_count(),
        spacing_mm: spacing,
        pixel_mm,
        min_spacing_mm: params.min_spacing_mm,
        pixels_per_cell: (cell_px[0] * cell_px[1]).max(1.0),
        flat_size_mm: flat.size,
        pixels_per_mm: cover.alpha,
        seam_vertices: grid.rows,
        flattening: params.flatten,
        distortion: flat.distortion,
        flipped_triangles: flat.flipped,
        thickness_range_mm: [tlo, thi],
        poisson_vertices: outer.poisson_vertices,
        wall_error,
        volume_mm3: volume,
        euler_characteristic: euler,
        self_intersections,
        plate_rim: plate_rim(params),
        fitting: fitting_report,
        image_controls: params.image,
        warnings,
        stage_seconds: times,
    };
    Ok(Lithophane {
        mesh: solid,
        inner,
        flat: flat_uv,
        thickness: inner_thickness,
        inner_to_mesh,
        flat_size: flat.size,
        cover,
        turn,
        report,
    })
}

/// The conformal map of a dense surface's simplified copy `m0`, computed on a regular grid of about
/// half [`FLATTEN_MAX_FACES`] faces laid over the copy by the paper's map (which cannot fold: its
/// fallback is a periodic Tutte map). Returns the map and the grid band opened at its own seam.
fn conformal_through_grid(
    cut: &cut::Cut,
    m0: &TriMesh,
    weights: &laplacian::Weights,
    pattern: &laplacian::Pattern,
    bottom: &[u32],
    top: &[u32],
) -> Result<(flatten::Flat, cut::Cut), LithoError> {
    let paper = flatten::flat_map(Flattening::Paper, cut, m0, weights, pattern, bottom, top)?;
    let spacing = (2.0 * paper.size[0] * paper.size[1] / (FLATTEN_MAX_FACES as f64 / 2.0)).sqrt();
    let g = grid::GridSize::for_spacing(paper.size, spacing);
    let band = grid::lift(&cut.mesh, &paper.uv, paper.size, &g)?;
    let path = cut::seam_path(&band.mesh, &band.bottom, &band.top)?;
    let grid_cut = cut::cut_along(&band.mesh, &path)?;
    let w = laplacian::cotangent_weights(&band.mesh);
    let p = laplacian::Pattern::new(&w, &band.mesh.positions)?;
    let flat = flatten::conformal(&grid_cut, &band.mesh, &w, &p, &band.bottom, &band.top)?;
    Ok((flat, grid_cut))
}

/// Cut and flatten `surface` with the paper's map (no refinement, no image): for previews.
pub fn unroll(surface: &TriMesh) -> Result<Unrolled, LithoError> {
    unroll_with(surface, Flattening::Paper)
}

/// Cut and flatten `surface` with the flat map `how`.
pub fn unroll_with(surface: &TriMesh, how: Flattening) -> Result<Unrolled, LithoError> {
    let loops = topology::check_lampshade(surface)?;
    let oriented = orient::orient(surface, &loops);
    let mut warnings: Vec<String> = oriented.turn.warning().into_iter().collect();
    let m = &oriented.mesh;
    let path = cut::seam_path(m, &oriented.bottom, &oriented.top)?;
    let cut = cut::cut_along(m, &path)?;
    let weights = laplacian::cotangent_weights(m);
    let pattern = laplacian::Pattern::new(&weights, &m.positions)?;
    let flat = flatten::flat_map(how, &cut, m, &weights, &pattern, &oriented.bottom, &oriented.top)?;
    if flat.fallback {
        warnings.push(
            "the paper's flattening inverted triangles; used a periodic harmonic map with the rims fixed"
                .into(),
        );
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
