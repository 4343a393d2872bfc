//! Resin slicing: sections, anti-aliased rasteriser, printer file formats, printer profiles.
//!
//! [`slice_mesh`] places a closed mesh on the plate (its +y axis along the printer's z, turned a
//! quarter about z when only that fits, centred, bottom rim at z = 0), cuts each layer's mid-plane, rasterises the contours with exact-area
//! anti-aliasing straight into `.goo` run-length data, and hands each finished layer to a sink in
//! order. Layers are made in parallel in small batches, so memory stays flat however many layers.

pub mod format;
pub mod pipeline;
pub mod profile;
pub(crate) mod raster;
pub mod section;
pub mod upright;

use crate::job::PrintLayer;
use crate::litho::StageTime;
use crate::mesh::TriMesh;
use format::goo::RleEncoder;
use profile::{Material, PrinterProfile};
use raster::{Quantiser, Rasteriser};
use rayon::prelude::*;
use section::{contour_breaks, edge_vertices, mid_plane, section, LayerBuckets, Segment};
use std::cell::RefCell;

/// Why a mesh could not be sliced.
#[derive(Debug, thiserror::Error)]
pub enum SliceError {
    /// Nothing to slice.
    #[error("the mesh has no triangles")]
    EmptyMesh,
    /// A vertex has a NaN or infinite coordinate.
    #[error("vertex {vertex} has a non-finite coordinate {position:?}")]
    NonFinite {
        /// Vertex index.
        vertex: usize,
        /// Its position.
        position: [f64; 3],
    },
    /// A setting is out of range.
    #[error("{0}")]
    Settings(String),
    /// The placed part exceeds the build volume.
    #[error(
        "the part is {:.2} × {:.2} × {:.2} mm (x × y × z{}) but {} builds {:.2} × {:.2} × {:.2} mm: too large by {}",
        size[0], size[1], size[2], turn.note(), printer, build[0], build[1], build[2], overflow_text(.overflow)
    )]
    TooLarge {
        /// Printer model name.
        printer: String,
        /// Part size on the plate in the turn that overflows least, mm.
        size: [f64; 3],
        /// That turn about the vertical axis.
        turn: PlateTurn,
        /// Build volume, mm.
        build: [f64; 3],
        /// How far each axis overflows (0 where it fits), mm.
        overflow: [f64; 3],
    },
    /// The mesh is not a closed, consistently oriented surface.
    #[error("the mesh is not a closed, consistently oriented solid: {0}")]
    NotClosed(String),
    /// A layer's section does not close (an open edge or a flipped face crosses it).
    #[error(
        "layer {layer} (z = {z_mm:.3} mm): the section does not close at {} (open edges or flipped faces there)",
        places(.at)
    )]
    OpenSection {
        /// Layer index.
        layer: u32,
        /// Mid-plane height above the plate, mm.
        z_mm: f64,
        /// Where, in the mesh's own coordinates (mm): midpoints of the offending mesh edges.
        at: Vec<[f64; 3]>,
    },
    /// The mesh file could not be read.
    #[error(transparent)]
    Read(#[from] crate::mesh::io::MeshIoError),
    /// The job file could not be written.
    #[error(transparent)]
    File(#[from] format::FormatError),
    /// The caller's layer sink failed.
    #[error("{0}")]
    Sink(SinkError),
}

/// A layer sink's failure: whatever the caller's error was (the slicer only passes it on).
pub(crate) type SinkError = Box<dyn std::error::Error + Send + Sync>;

impl From<SinkError> for SliceError {
    fn from(e: SinkError) -> Self {
        SliceError::Sink(e)
    }
}

fn overflow_text(o: &[f64; 3]) -> String {
    let parts: Vec<String> = ["x", "y", "z"]
        .iter()
        .zip(o)
        .filter(|(_, &v)| v > 0.0)
        .map(|(a, v)| format!("{v:.2} mm in {a}"))
        .collect();
    parts.join(", ")
}

fn places(at: &[[f64; 3]]) -> String {
    let mut s: Vec<String> =
        at.iter().take(5).map(|p| format!("({:.3}, {:.3}, {:.3})", p[0], p[1], p[2])).collect();
    if at.len() > 5 {
        s.push(format!("and {} more", at.len() - 5));
    }
    s.join(", ")
}

/// How to slice: layer height (the material's if `None`) and anti-aliasing steps.
#[derive(Clone, Debug)]
pub struct SliceOptions {
    /// Layer height in mm; the material's default when `None`.
    pub layer_height_mm: Option<f64>,
    /// Grey steps per edge pixel, 1 (no anti-aliasing) ..= 16.
    pub aa: u8,
}

impl Default for SliceOptions {
    fn default() -> Self {
        SliceOptions { layer_height_mm: None, aa: 16 }
    }
}

/// How the part is turned about the printer's vertical axis to fit the plate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum PlateTurn {
    /// Plate (x, y, z) = mesh (x, −z, y): the mesh's +y up, its x along the plate's x.
    None,
    /// A further quarter turn: plate (x, y, z) = mesh (z, x, y).
    Quarter,
}

impl PlateTurn {
    /// The turn in degrees (0 or 90).
    pub fn degrees(self) -> u32 {
        match self {
            PlateTurn::None => 0,
            PlateTurn::Quarter => 90,
        }
    }

    /// Mesh coordinates in the plate's frame before centring. Both are proper rotations (an axis
    /// permutation with determinant +1), so faces keep their orientation and the part its handedness.
    pub(crate) fn to_plate(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            PlateTurn::None => [p[0], -p[2], p[1]],
            PlateTurn::Quarter => [p[2], p[0], p[1]],
        }
    }

    fn note(self) -> &'static str {
        match self {
            PlateTurn::None => "",
            PlateTurn::Quarter => ", turned 90° about z",
        }
    }
}

/// The turn that fits the part of unturned plate size `size` into `build`, preferring no turn.
///
/// `Err` carries the turn that overflows least (by total mm; no turn on a tie), its size and the
/// overflow per axis.
pub(crate) fn plate_fit(
    size: [f64; 3],
    build: [f64; 3],
) -> Result<PlateTurn, (PlateTurn, [f64; 3], [f64; 3])> {
    let turned = [size[1], size[0], size[2]];
    let over = |s: [f64; 3]| [0, 1, 2].map(|k| (s[k] - build[k]).max(0.0));
    let (o0, o1) = (over(size), over(turned));
    let fits = |o: &[f64; 3]| o.iter().all(|&v| v == 0.0);
    if fits(&o0) {
        Ok(PlateTurn::None)
    } else if fits(&o1) {
        Ok(PlateTurn::Quarter)
    } else if o1.iter().sum::<f64>() < o0.iter().sum::<f64>() {
        Err((PlateTurn::Quarter, turned, o1))
    } else {
        Err((PlateTurn::None, size, o0))
    }
}

/// Where the part sits: plate coordinates are `turn.to_plate(mesh)` shifted by `offset_mm`.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    /// Size on the plate (x, y, z), mm.
    pub size_mm: [f64; 3],
    /// How the part is turned about the vertical axis.
    pub turn: PlateTurn,
    /// Added to the turned mesh coordinates to centre it and put its bottom at z = 0, mm.
    pub offset_mm: [f64; 3],
    /// Layer height, mm.
    pub layer_height_mm: f64,
    /// Number of layers.
    pub layers: u32,
}

/// One finished layer as the sink receives it.
#[derive(Clone, Debug)]
pub struct SlicedLayer {
    /// What the printer executes; `mask` is the `.goo` image data.
    pub layer: PrintLayer,
    /// Exposed area (grey-weighted), mm².
    pub lit_area_mm2: f64,
}

/// Totals of a slice.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SliceSummary {
    /// Number of layers.
    pub layers: u32,
    /// Layer height, mm.
    pub layer_height_mm: f64,
    /// Part size on the plate (x, y, z), mm.
    pub size_mm: [f64; 3],
    /// How the part was turned about the vertical axis to fit the plate.
    pub turn: PlateTurn,
    /// Estimated print time (exposure, light-off delays, lift and retract moves), s.
    pub print_time_s: f64,
    /// Resin volume from the exposed (grey-weighted) areas, mm³.
    pub resin_volume_mm3: f64,
    /// Resin weight, g.
    pub resin_weight_g: f64,
    /// Resin cost in the material's currency.
    pub resin_price: f64,
    /// Exposed area of each layer, mm².
    pub lit_area_mm2: Vec<f64>,
    /// Total size of the encoded masks, bytes.
    pub mask_bytes: u64,
}

/// Place `mesh` on `printer`'s plate and check it fits.
pub fn place(
    mesh: &TriMesh,
    printer: &PrinterProfile,
    layer_height_mm: f64,
) -> Result<Placement, SliceError> {
    if mesh.triangles.is_empty() {
        return Err(SliceError::EmptyMesh);
    }
    if let Some(v) = mesh.positions.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(SliceError::Settings(format!(
            "vertex {v} has a non-finite coordinate {:?}",
            mesh.positions[v]
        )));
    }
    let (lo, hi) = mesh.bounds().ok_or(SliceError::EmptyMesh)?;
    let build = [printer.display_mm[0], printer.display_mm[1], printer.z_max_mm];
    let size = [hi[0] - lo[0], hi[2] - lo[2], hi[1] - lo[1]];
    let turn = plate_fit(size, build).map_err(|(turn, size, overflow)| SliceError::TooLarge {
        printer: printer.name.clone(),
        size,
        turn,
        build,
        overflow,
    })?;
    // The turns permute axes with signs, so the turned box is spanned by the turned corners.
    let (a, b) = (turn.to_plate(lo), turn.to_plate(hi));
    let (min, max) = ([0, 1, 2].map(|k| a[k].min(b[k])), [0, 1, 2].map(|k| a[k].max(b[k])));
    let size = [0, 1, 2].map(|k| max[k] - min[k]);
    let offset = [-(min[0] + max[0]) / 2.0, -(min[1] + max[1]) / 2.0, -min[2]];
    // Round to the nearest layer count: every mid-plane then lies inside the part (none sampled in
    // air above a thin remainder), the printed height is within half a layer, and float noise in
    // the mesh (an f32 STL's 0.30000001 mm) cannot add a layer.
    let layers = (size[2] / layer_height_mm).round().max(1.0) as u32;
    Ok(Placement { size_mm: size, turn, offset_mm: offset, layer_height_mm, layers })
}

/// What one layer prints with (everything but the mask), per the material's bottom/transition rules.
pub fn layer_settings(material: &Material, index: u32, layer_height_mm: f64) -> PrintLayer {
    let bottom = material.is_bottom_layer(index);
    PrintLayer {
        index,
        z_mm: ((index + 1) as f64 * layer_height_mm) as f32,
        exposure_s: material.exposure_for_layer(index) as f32,
        light_off_delay_s: if bottom { material.bottom_light_off_delay_s } else { material.light_off_delay_s }
            as f32,
        lift_mm: if bottom { material.bottom_lift_mm } else { material.lift_mm } as f32,
        lift_speed_mm_min: if bottom { material.bottom_lift_speed_mm_min } else { material.lift_speed_mm_min }
            as f32,
        retract_speed_mm_min: if bottom {
            material.bottom_retract_speed_mm_min
        } else {
            material.retract_speed_mm_min
        } as f32,
        pwm: if bottom { material.bottom_pwm } else { material.pwm },
        mask: Vec::new(),
    }
}

/// Seconds a layer takes: light-off delay, exposure, lift and retract over the lift distance.
pub fn layer_seconds(l: &PrintLayer) -> f64 {
    l.seconds()
}

/// Refuse meshes that are not closed, oriented 2-manifolds, naming where the problems are.
///
/// Uses `mesh::topology::edge_report`. [`slice_mesh`] also refuses sections that do not close,
/// so a bad mesh never becomes garbage layers even without this whole-mesh check.
pub fn check_closed(mesh: &TriMesh) -> Result<(), SliceError> {
    let r = crate::mesh::topology::edge_report(mesh);
    let mid = |e: &[u32; 2]| {
        let (a, b) = (mesh.positions[e[0] as usize], mesh.positions[e[1] as usize]);
        [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0]
    };
    let mut problems = Vec::new();
    for (what, edges) in [
        ("open edges", &r.boundary_edges),
        ("edges shared by more than two faces", &r.nonmanifold_edges),
        ("edges of flipped faces", &r.misoriented_edges),
    ] {
        if !edges.is_empty() {
            let at: Vec<[f64; 3]> = edges.iter().map(mid).collect();
            problems.push(format!("{} {what} at {}", edges.len(), places(&at)));
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(SliceError::NotClosed(problems.join("; ")))
    }
}

/// A triangle active in a batch of layers, with the layers it crosses.
#[derive(Clone, Copy)]
struct Active {
    t: u32,
    first: u32,
    last: u32,
}

/// Per-thread scratch reused across layers.
struct Workspace {
    raster: Rasteriser,
    segments: Vec<Segment>,
}

thread_local! {
    static WORKSPACE: RefCell<Option<Workspace>> = const { RefCell::new(None) };
}

/// Layers made per parallel batch: enough to keep the cores busy, few enough to keep memory flat.
const BATCH: u32 = 32;
/// Bytes (masks and encoded data) a batch may hold: a format whose layers are large (`.cbddlp`'s
/// bit planes at 12K are 7.6 MB a layer) makes smaller batches, so memory stays bounded by bytes.
const BATCH_BYTES: usize = 24 << 20;
/// Fewest layers a batch holds, whatever their size: one per core and then some.
const MIN_BATCH: u32 = 4;

/// Slice `mesh` for `printer` and `material`, calling `sink` with each layer in order as it is made.
///
/// The mesh must be closed and consistently oriented (see [`check_closed`]); a section that does not
/// close is an error naming where. Returns the totals.
pub fn slice_mesh(
    mesh: &TriMesh,
    printer: &PrinterProfile,
    material: &Material,
    opts: &SliceOptions,
    mut sink: impl FnMut(SlicedLayer) -> Result<(), SinkError>,
) -> Result<SliceSummary, SliceError> {
    slice_layers(mesh, printer, material, opts, None, |l, _| sink(l).map(|()| None))
}

/// The slicer: `sink` gets each layer in order, with its data from `encoder` (run in parallel with
/// the other layers of its batch) when there is one, and may hand its mask buffer back for reuse.
fn slice_layers(
    mesh: &TriMesh,
    printer: &PrinterProfile,
    material: &Material,
    opts: &SliceOptions,
    encoder: Option<&dyn format::LayerEncoder>,
    mut sink: impl FnMut(SlicedLayer, Option<format::EncodedLayer>) -> Result<Option<Vec<u8>>, SinkError>,
) -> Result<SliceSummary, SliceError> {
    let h = opts.layer_height_mm.unwrap_or(material.layer_height_mm);
    if !(h.is_finite() && (0.005..=0.5).contains(&h)) {
        return Err(SliceError::Settings(format!("layer height {h} mm is outside 0.005..=0.5 mm")));
    }
    if !(1..=16).contains(&opts.aa) {
        return Err(SliceError::Settings(format!("anti-aliasing {} is outside 1..=16", opts.aa)));
    }
    let placement = place(mesh, printer, h)?;
    let [w, hp] = printer.resolution_px;
    let [px, py] = printer.pitch_mm();
    let (dw, dh) = (printer.display_mm[0], printer.display_mm[1]);
    let off = placement.offset_mm;
    // Positions in raster units: x in pixels from the left, y in pixel rows from the top, z in mm.
    // Unmirrored, the image is the section seen from above (plate +y at row 0); the profile's
    // mirror flags turn it into what the printer's panel must show (see `PrinterProfile::mirror_x`).
    let positions: Vec<[f64; 3]> = mesh
        .positions
        .par_iter()
        .map(|&p| {
            let q = placement.turn.to_plate(p);
            let (x, y, z) = (q[0] + off[0], q[1] + off[1], q[2] + off[2]);
            let mut u = (x + dw / 2.0) / px;
            let mut v = (dh / 2.0 - y) / py;
            if printer.mirror_x {
                u = w as f64 - u;
            }
            if printer.mirror_y {
                v = hp as f64 - v;
            }
            [u, v, z]
        })
        .collect();
    let tris = &mesh.triangles[..];
    let n = placement.layers;
    let buckets = LayerBuckets::new(&positions, tris, n, h);
    let q = Quantiser::new(opts.aa);
    let pixel_area = px * py;

    // Mask buffers the sink handed back, reused by the next layers (no allocation per layer).
    let spare_masks = std::sync::Mutex::new(Vec::<Vec<u8>>::new());
    let make_layer = |i: u32, active: &[Active]| -> Result<(Vec<u8>, f64), SliceError> {
        WORKSPACE.with(|cell| {
            let mut slot = cell.borrow_mut();
            if slot.as_ref().is_none_or(|ws| ws.raster.width() != w || ws.raster.height() != hp) {
                *slot = Some(Workspace { raster: Rasteriser::new(w, hp), segments: Vec::new() });
            }
            let ws = slot.as_mut().unwrap();
            ws.segments.clear();
            let zc = mid_plane(i, h);
            let crossing = active.iter().filter(|a| a.first <= i && i <= a.last).map(|a| a.t);
            section(&positions, tris, crossing, zc, &mut ws.segments);
            if let Some(breaks) = contour_breaks(&ws.segments) {
                let at = breaks
                    .iter()
                    .map(|&k| {
                        let [a, b] = edge_vertices(k).map(|v| mesh.positions[v as usize]);
                        [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0]
                    })
                    .collect();
                return Err(SliceError::OpenSection { layer: i, z_mm: zc, at });
            }
            for s in &ws.segments {
                ws.raster.add_line(s.a[0], s.a[1], s.b[0], s.b[1]);
            }
            let buf = spare_masks.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default();
            let mut enc = RleEncoder::with_buffer(buf);
            let mut lit = 0u64;
            ws.raster.drain_runs(&q, |g, len| {
                lit += g as u64 * len as u64;
                enc.run(g, len);
            });
            Ok((enc.finish(), lit as f64 / 255.0 * pixel_area))
        })
    };

    let mut summary = SliceSummary {
        layers: n,
        layer_height_mm: h,
        size_mm: placement.size_mm,
        turn: placement.turn,
        print_time_s: 0.0,
        resin_volume_mm3: 0.0,
        resin_weight_g: 0.0,
        resin_price: 0.0,
        lit_area_mm2: Vec::with_capacity(n as usize),
        mask_bytes: 0,
    };
    // A producer thread makes batches (each in parallel on rayon's pool) while this thread hands
    // the previous batch to the sink, so writing overlaps slicing. The channel holds one batch:
    // at most three batches of layers exist at once, whatever the layer count, each of at most
    // BATCH_BYTES once its layers are known to be large.
    type Made = (Vec<u8>, f64, Option<format::EncodedLayer>);
    type Batch = (u32, Vec<Result<Made, SliceError>>);
    std::thread::scope(|scope| -> Result<(), SliceError> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Batch>(1);
        let buckets = &buckets;
        let make_layer = &make_layer;
        scope.spawn(move || {
            let mut active: Vec<Active> = Vec::new();
            let mut start = 0;
            let mut batch = BATCH;
            while start < n {
                let end = (start + batch).min(n);
                active.retain(|a| a.last >= start);
                active.extend(buckets.starting_in(start..end).iter().map(|&t| {
                    let (first, last) = buckets.span(t);
                    Active { t, first, last }
                }));
                let made = (start..end)
                    .into_par_iter()
                    .map(|i| {
                        let (mask, lit) = make_layer(i, &active)?;
                        // The format's own encoding, here on the pool rather than on the writer's thread.
                        let encoded = encoder.map(|e| e.encode(i, &mask)).transpose()?;
                        Ok((mask, lit, encoded))
                    })
                    .collect::<Vec<Result<Made, SliceError>>>();
                // The next batch as large as the byte budget allows, by this batch's layer sizes.
                let held: usize = made
                    .iter()
                    .flatten()
                    .map(|(mask, _, e)| mask.len() + e.as_ref().map_or(0, format::EncodedLayer::bytes))
                    .sum();
                let per_layer = held / made.len().max(1);
                batch =
                    u32::try_from(BATCH_BYTES / per_layer.max(1)).unwrap_or(BATCH).clamp(MIN_BATCH, BATCH);
                // A closed channel means the consumer stopped on an error: stop too.
                if tx.send((start, made)).is_err() {
                    return;
                }
                start = end;
            }
        });
        for (start, made) in rx {
            for (i, r) in (start..).zip(made) {
                let (mask, lit, encoded) = r?;
                let mut layer = layer_settings(material, i, h);
                summary.print_time_s += layer_seconds(&layer);
                summary.resin_volume_mm3 += lit * h;
                summary.lit_area_mm2.push(lit);
                summary.mask_bytes += mask.len() as u64;
                layer.mask = mask;
                if let Some(spare) = sink(SlicedLayer { layer, lit_area_mm2: lit }, encoded)? {
                    spare_masks.lock().unwrap_or_else(|e| e.into_inner()).push(spare);
                }
            }
        }
        Ok(())
    })?;
    summary.resin_weight_g = summary.resin_volume_mm3 / 1000.0 * material.density_g_ml;
    summary.resin_price = summary.resin_volume_mm3 / 1e6 * material.price_per_litre;
    Ok(summary)
}

/// Renders a job file's preview images at the given sizes (width, height), in that order.
pub type PreviewRenderer<'a> = dyn Fn(&TriMesh, &[(u32, u32)]) -> Vec<image::RgbImage> + Sync + 'a;

/// Slice `mesh` into the job file `out` in `printer`'s format, passing each layer to `also` as well
/// (the printer link, layer images). `previews` renders the file's images at the sizes it is given
/// (the caller's renderer, `preview` in the binary and the farm); it runs on its own thread while the
/// layers are made. The file appears under its name only when complete.
#[allow(clippy::too_many_arguments)]
pub fn slice_to_file(
    mesh: &TriMesh,
    printer: &PrinterProfile,
    material_key: &str,
    material: &Material,
    opts: &SliceOptions,
    previews: impl FnOnce(&[(u32, u32)]) -> Vec<image::RgbImage> + Send,
    out: &std::path::Path,
    also: impl FnMut(&SlicedLayer) -> Result<(), SinkError>,
) -> Result<SliceSummary, SliceError> {
    slice_to_file_timed(mesh, printer, material_key, material, opts, previews, out, also).map(|(s, _)| s)
}

/// [`slice_to_file`], also returning wall seconds of its stages: previews (rendered on their own
/// thread while slicing runs), slice (sections to written layers) and finish (header, sync, rename).
#[allow(clippy::too_many_arguments)]
pub(crate) fn slice_to_file_timed(
    mesh: &TriMesh,
    printer: &PrinterProfile,
    material_key: &str,
    material: &Material,
    opts: &SliceOptions,
    previews: impl FnOnce(&[(u32, u32)]) -> Vec<image::RgbImage> + Send,
    out: &std::path::Path,
    mut also: impl FnMut(&SlicedLayer) -> Result<(), SinkError>,
) -> Result<(SliceSummary, Vec<StageTime>), SliceError> {
    use std::time::Instant;
    let h = opts.layer_height_mm.unwrap_or(material.layer_height_mm);
    // Fail on size before creating any file.
    let placed = place(mesh, printer, h)?;
    let mut header = job_header(printer, material_key, material, h, opts.aa, None);
    header.layers = placed.layers;
    let sizes = header.format.format.preview_sizes();
    // The previews go in with the final header, so they are rendered while the layers are made.
    let mut writer = format::create(out, &header)?;
    let encoder = writer.encoder();
    let started = Instant::now();
    let (summary, previews, preview_s) = std::thread::scope(|scope| {
        let previews = scope.spawn(|| {
            let t = Instant::now();
            let p = previews(sizes);
            (p, t.elapsed().as_secs_f64())
        });
        let summary = slice_layers(mesh, printer, material, opts, encoder.as_deref(), |l, encoded| {
            match encoded {
                Some(e) => writer.write_encoded(&l.layer, e)?,
                None => writer.write_layer(&l.layer)?,
            }
            also(&l)?;
            Ok(Some(l.layer.mask))
        });
        let (p, s) = previews.join().expect("preview thread");
        summary.map(|summary| (summary, p, s))
    })?;
    let slice_s = started.elapsed().as_secs_f64();
    let t = Instant::now();
    writer.finish(&job_header(printer, material_key, material, h, opts.aa, Some(&summary)), &previews)?;
    let times = [("previews", preview_s), ("slice", slice_s), ("finish", t.elapsed().as_secs_f64())]
        .map(|(stage, seconds)| StageTime { stage: stage.into(), seconds })
        .to_vec();
    Ok((summary, times))
}

/// The job file's header: printer, format, material settings and, when known, the slice totals.
pub fn job_header(
    printer: &PrinterProfile,
    material_key: &str,
    material: &Material,
    layer_height_mm: f64,
    aa: u8,
    summary: Option<&SliceSummary>,
) -> format::JobHeader {
    let m = material;
    let mut h = format::JobHeader {
        format: printer.file_format(),
        printer_name: printer.name.clone(),
        material_name: material_key.into(),
        resolution_px: printer.resolution_px,
        display_mm: [printer.display_mm[0] as f32, printer.display_mm[1] as f32],
        z_max_mm: printer.z_max_mm as f32,
        mirror_x: printer.mirror_x,
        mirror_y: printer.mirror_y,
        layer_height_mm: layer_height_mm as f32,
        layers: 0,
        aa,
        settings: format::PrintSettings {
            bottom_layers: m.bottom_layers,
            transition_layers: m.transition_layers,
            exposure_s: m.exposure_s as f32,
            bottom_exposure_s: m.bottom_exposure_s as f32,
            light_off_s: m.light_off_delay_s as f32,
            bottom_light_off_s: m.bottom_light_off_delay_s as f32,
            lift_mm: m.lift_mm as f32,
            bottom_lift_mm: m.bottom_lift_mm as f32,
            lift_speed_mm_min: m.lift_speed_mm_min as f32,
            bottom_lift_speed_mm_min: m.bottom_lift_speed_mm_min as f32,
            retract_speed_mm_min: m.retract_speed_mm_min as f32,
            bottom_retract_speed_mm_min: m.bottom_retract_speed_mm_min as f32,
            pwm: m.pwm,
            bottom_pwm: m.bottom_pwm,
        },
        print_time_s: 0.0,
        volume_mm3: 0.0,
        weight_g: 0.0,
        price: 0.0,
    };
    if let Some(s) = summary {
        h.layers = s.layers;
        h.print_time_s = s.print_time_s as f32;
        h.volume_mm3 = s.resin_volume_mm3 as f32;
        h.weight_g = s.resin_weight_g as f32;
        h.price = s.resin_price as f32;
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solids;
    use format::goo::decode_runs;
    use profile::Profiles;

    fn small_printer() -> PrinterProfile {
        PrinterProfile {
            name: "test".into(),
            resolution_px: [400, 300],
            display_mm: [40.0, 30.0],
            z_max_mm: 20.0,
            mirror_x: false,
            mirror_y: false,
            format: format::Format::Goo,
            format_version: None,
        }
    }

    #[test]
    fn ring_layers_cover_the_annulus_and_get_their_settings() {
        let p = Profiles::builtin();
        let m = p.material("standard").unwrap();
        let mesh = solids::closed_ring(12.0, 2.0, 1.0, 1024);
        let mut layers = Vec::new();
        let s = slice_mesh(
            &mesh,
            &small_printer(),
            m,
            &SliceOptions { layer_height_mm: Some(0.1), aa: 16 },
            |l| {
                layers.push(l);
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(s.layers, 10);
        let exact = std::f64::consts::PI * (144.0 - 100.0);
        for l in &layers {
            let mut lit = 0f64;
            decode_runs(&l.layer.mask, |g, n| lit += g as f64 / 255.0 * n as f64).unwrap();
            let area = lit * 0.01;
            assert!((area - exact).abs() / exact < 5e-4, "layer {}: {area} vs {exact}", l.layer.index);
            assert!((l.lit_area_mm2 - area).abs() < 1e-9);
        }
        assert_eq!(layers[0].layer.exposure_s, m.bottom_exposure_s as f32);
        assert_eq!(layers[9].layer.exposure_s, m.exposure_s as f32);
        assert!((layers[9].layer.z_mm - 1.0).abs() < 1e-6);
    }

    #[test]
    fn a_failing_sink_stops_the_slice_with_its_error() {
        let mesh = solids::closed_ring(12.0, 2.0, 10.0, 64);
        let m = Profiles::builtin().material("standard").unwrap().clone();
        let mut seen = 0;
        let e = slice_mesh(&mesh, &small_printer(), &m, &SliceOptions::default(), |l| {
            seen += 1;
            if l.layer.index >= 40 {
                return Err(format!("disk full at layer {}", l.layer.index).into());
            }
            Ok(())
        })
        .unwrap_err();
        assert_eq!(seen, 41);
        assert!(matches!(e, SliceError::Sink(_)) && e.to_string().contains("disk full at layer 40"), "{e}");
    }

    #[test]
    fn too_large_names_the_overflow_per_axis() {
        let mesh = solids::closed_ring(20.0, 2.0, 25.0, 64);
        let e = slice_mesh(
            &mesh,
            &small_printer(),
            Profiles::builtin().material("standard").unwrap(),
            &SliceOptions::default(),
            |_| Ok(()),
        )
        .unwrap_err();
        match &e {
            SliceError::TooLarge { overflow, .. } => {
                assert!(
                    overflow[0] == 0.0
                        && (overflow[1] - 10.0).abs() < 1e-9
                        && (overflow[2] - 5.0).abs() < 1e-9
                );
            }
            other => panic!("{other}"),
        }
        let msg = e.to_string();
        assert!(
            msg.contains("10.00 mm in y") && msg.contains("5.00 mm in z") && !msg.contains("in x"),
            "{msg}"
        );
    }

    #[test]
    fn plate_fit_prefers_no_turn_turns_when_only_that_fits_and_names_the_least_overflow() {
        let plate = [218.88, 122.88, 260.0];
        assert_eq!(plate_fit([100.0, 100.0, 50.0], plate), Ok(PlateTurn::None));
        // The shade: 118 × 127 fits only turned.
        assert_eq!(plate_fit([118.0, 127.0, 200.0], plate), Ok(PlateTurn::Quarter));
        assert_eq!(plate_fit([127.0, 118.0, 200.0], plate), Ok(PlateTurn::None));
        // Too tall either way: no turn (a tie), overflow only in z.
        let (turn, _, o) = plate_fit([118.0, 100.0, 300.0], plate).unwrap_err();
        assert_eq!((turn, o), (PlateTurn::None, [0.0, 0.0, 40.0]));
        // Too wide both ways: the turn that overflows less (2 + 0 mm turned, 1.12 + 7.12 unturned).
        let (turn, size, o) = plate_fit([130.0, 220.0, 10.0], plate).unwrap_err();
        assert_eq!((turn, size), (PlateTurn::Quarter, [220.0, 130.0, 10.0]));
        assert!((o[0] - 1.12).abs() < 1e-9 && (o[1] - 7.12).abs() < 1e-9 && o[2] == 0.0, "{o:?}");
    }

    #[test]
    fn a_part_that_fits_only_turned_is_sliced_turned_with_its_area() {
        // 24 × 36 mm box (plate x × y unturned) on a 40 × 30 mm plate: only the quarter turn fits.
        let mesh = solids::block([24.0, 1.0, 36.0]);
        let p = small_printer();
        let placed = place(&mesh, &p, 0.1).unwrap();
        assert_eq!(placed.turn, PlateTurn::Quarter);
        assert!((placed.size_mm[0] - 36.0).abs() < 1e-9 && (placed.size_mm[1] - 24.0).abs() < 1e-9);
        let m = Profiles::builtin().material("standard").unwrap().clone();
        let mut areas = Vec::new();
        let s = slice_mesh(&mesh, &p, &m, &SliceOptions { layer_height_mm: Some(0.1), aa: 16 }, |l| {
            areas.push(l.lit_area_mm2);
            Ok(())
        })
        .unwrap();
        assert_eq!((s.turn, s.layers), (PlateTurn::Quarter, 10));
        assert!(areas.iter().all(|a| (a - 24.0 * 36.0).abs() < 1e-6), "{areas:?}");
    }

    #[test]
    fn an_open_mesh_is_refused_with_where() {
        let mut mesh = solids::closed_ring(10.0, 2.0, 1.0, 64);
        // Drop one outer-wall face: the hole is at radius 10, angle 0 (+z), 0 < y < 1.
        mesh.triangles.remove(0);
        let e = slice_mesh(
            &mesh,
            &small_printer(),
            Profiles::builtin().material("standard").unwrap(),
            &SliceOptions::default(),
            |_| Ok(()),
        )
        .unwrap_err();
        match e {
            SliceError::OpenSection { layer: 0, at, .. } => {
                assert!(at.iter().all(|p| p[2] > 9.0 && p[0].abs() < 1.5), "{at:?}");
            }
            other => panic!("{other}"),
        }
    }
}
