//! The preview sheet: renders, unrolled light beside the target, distortion and thickness maps with
//! scales, and a caption with the fidelity score, on one fixed-size image.

use super::colormap::{diverging, sequential};
use super::fidelity::{compare, Fidelity};
use super::flatmap::{
    area_ratios, measured_thickness, per_face_grid, resample_area, CoverFit, FlatGrid, FlatRect,
};
use super::font::{draw_text, text_width, CELL};
use super::render::{render_lit, View, BACKGROUND, UNMEASURED};
use super::thickness::{measure_inner, measure_solid, ThicknessMap, WallProbe};
use super::Optics;
use crate::litho::flatten::{sigma_ratios, Stats};
use crate::litho::image::GrayImage;
use crate::litho::mapping::{self, ImageControls};
use crate::mesh::TriMesh;
use image::{imageops, Rgb, RgbImage};

/// Sheet width in pixels.
pub const SHEET_WIDTH: u32 = 1600;
/// Sheet height in pixels.
pub const SHEET_HEIGHT: u32 = 1280;
/// The comparison grid never has more than this many pixels on its long side.
const MAX_GRID: usize = 1200;

const PANEL: [u8; 3] = [30, 30, 38];
const TEXT: [u8; 3] = [235, 235, 235];
const DIM: [u8; 3] = [150, 150, 160];

/// Names and facts shown in the caption.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Labels {
    /// The final mesh's file name.
    pub mesh: String,
    /// The input surface's file name.
    pub surface: String,
    /// The target image's file name, if any.
    pub image: Option<String>,
    /// Printer name, if known.
    pub printer: Option<String>,
    /// Material name, if known.
    pub material: Option<String>,
}

/// What a preview sheet is made from.
#[derive(Clone, Copy, Debug)]
pub struct SheetInput<'a> {
    /// The final closed lampshade.
    pub mesh: &'a TriMesh,
    /// Its inner surface, cut at the seam (outward normals), as flattened.
    pub inner: &'a TriMesh,
    /// Flat coordinates (mm) of each `inner` vertex.
    pub flat: &'a [[f64; 2]],
    /// The flat rectangle the image was fitted to (`None`: the bounding box of `flat`).
    pub rect: Option<FlatRect>,
    /// The target image (grey 0..1), if known.
    pub image: Option<&'a GrayImage>,
    /// How the image was fitted and toned (the target is drawn and scored as mapped).
    pub controls: ImageControls,
    /// Vertices of `mesh` from this index on are a fitting's or a brim's: thick, drawn dark rather
    /// than measured as wall.
    pub fitting_from: Option<usize>,
    /// Material and thickness range.
    pub optics: Optics,
    /// Caption texts.
    pub labels: &'a Labels,
    /// Flat maps whose shape distortion the sheet draws side by side in place of the area distortion
    /// (empty: the area distortion of `flat`).
    pub compare: &'a [MapToCompare<'a>],
}

/// One flat map of the inner surface in the sheet's distortion comparison.
#[derive(Clone, Copy, Debug)]
pub struct MapToCompare<'a> {
    /// Its name on the sheet (`paper`, `conformal`).
    pub name: &'a str,
    /// Flat coordinates (mm) of each `inner` vertex under this map.
    pub flat: &'a [[f64; 2]],
    /// Its flat rectangle.
    pub rect: FlatRect,
}

/// The shape distortion of one compared flat map, as drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct ComparedMap {
    /// The map's name.
    pub name: String,
    /// Median σ1/σ2 over the inner surface's faces (1 = shapes kept).
    pub sigma_ratio_median: f64,
    /// Median flat / surface area per face, relative to the whole map's (1 = areas kept).
    pub area_ratio_median: f64,
    /// Columns and rows of its grid.
    pub grid_size: [usize; 2],
    /// Per grid pixel: σ1/σ2 of the face under it (`NaN` off the map).
    pub sigma_grid: Vec<f32>,
}

/// A finished preview and the numbers behind it.
#[derive(Clone, Debug)]
pub struct Preview {
    /// The sheet, [`SHEET_WIDTH`] × [`SHEET_HEIGHT`].
    pub sheet: RgbImage,
    /// SSIM/PSNR of the light through the measured wall against the target (`None` without an image or
    /// when too little of the wall could be measured).
    pub fidelity: Option<Fidelity>,
    /// Measured thickness at each inner-surface vertex (along its normal, to the outer wall).
    pub inner_thickness: ThicknessMap,
    /// Light let through at each vertex of the final mesh, relative to the thinnest wall (`NaN` where
    /// unmeasured): what the renders and the `.goo` previews show.
    pub vertex_light: Vec<f32>,
    /// Bounding-box size of the final mesh in mm.
    pub size_mm: [f64; 3],
    /// The flat rectangle's width L and height D in mm.
    pub flat_size_mm: [f64; 2],
    /// Columns and rows of the comparison grid laid over the flat rectangle.
    pub grid_size: [usize; 2],
    /// Per grid pixel: light through the measured wall, normalised between Tmax (0) and Tmin (1);
    /// `NaN` off the flat map or where not measured.
    pub unrolled_light: Vec<f32>,
    /// Per grid pixel: the target image's cover-fit crop, normalised grey (with an image only).
    pub target: Option<Vec<f32>>,
    /// Per grid pixel: measured wall thickness in mm (`NaN` where not measured).
    pub thickness_grid: Vec<f32>,
    /// The compared flat maps' shape distortion, in the order asked (empty unless asked).
    pub compared: Vec<ComparedMap>,
}

impl Preview {
    /// Write the sheet as PNG: to a temporary file beside `path`, then renamed over it, so an
    /// interrupted write never leaves a half-written preview.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), image::ImageError> {
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
        let tmp = tempfile::Builder::new().prefix(".preview-").suffix(".png.tmp").tempfile_in(dir)?;
        self.sheet.write_to(&mut std::io::BufWriter::new(tmp.as_file()), image::ImageFormat::Png)?;
        tmp.as_file().sync_all()?;
        // A temporary file is private (0600); a preview is an ordinary file for whoever looks at it.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            tmp.as_file().set_permissions(std::fs::Permissions::from_mode(0o644))?;
        }
        tmp.persist(path).map_err(|e| image::ImageError::IoError(e.error))?;
        Ok(())
    }

    /// One line saying which inner-surface vertices could not be measured, `None` if all were.
    pub fn unmeasured_summary(&self) -> Option<String> {
        let (off, hole) = self.inner_thickness.unmeasured_counts();
        if off + hole == 0 {
            return None;
        }
        let n = self.inner_thickness.per_vertex.len();
        let mut parts = Vec::new();
        if off > 0 {
            parts.push(format!("{off} not on the mesh's inner wall"));
        }
        if hole > 0 {
            parts.push(format!("{hole} with no outer wall along the normal"));
        }
        Some(format!(
            "thickness not measured at {} of {n} inner-surface vertices ({})",
            off + hole,
            parts.join(", ")
        ))
    }
}

/// Measure the final mesh, score it and draw the sheet.
pub fn build_preview(input: &SheetInput) -> Preview {
    let optics = input.optics;
    let mesh = input.mesh;
    let probe = WallProbe::new(mesh, 3.0 * optics.tmax + 1.0);
    let solid = measure_solid(&probe, mesh);
    let fitting_from = input.fitting_from.unwrap_or(usize::MAX);
    let vertex_light: Vec<f32> = solid
        .per_vertex
        .iter()
        .enumerate()
        .map(|(v, r)| match r {
            _ if v >= fitting_from => 0.0,
            Ok(d) => optics.relative_light(*d) as f32,
            Err(_) => f32::NAN,
        })
        .collect();
    let inner_thickness = measure_inner(&probe, input.inner);

    let rect = input.rect.unwrap_or_else(|| FlatRect::bounding(input.flat));
    let grid = FlatGrid::new(rect, grid_long_side(rect, mesh, input.image));
    let thick = measured_thickness(&grid, input.inner, input.flat, &probe);
    let light: Vec<f32> = thick
        .iter()
        .map(|&d| if d.is_finite() { optics.normalised_light(d as f64) as f32 } else { f32::NAN })
        .collect();
    let target = input.image.map(|img| target_grid(img, rect, &grid, &input.controls));
    // A score needs most of the wall: with less, it would describe only the part that is there.
    let fidelity = target
        .as_ref()
        .and_then(|t| compare(&light, t, grid.width, grid.height))
        .filter(|f| f.coverage > 0.5);
    let ratios = area_ratios(input.inner, input.flat);
    let distortion = per_face_grid(&grid, input.inner, input.flat, &ratios);

    let size_mm =
        mesh.bounds().map(|(lo, hi)| [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]]).unwrap_or([0.0; 3]);
    let mut preview = Preview {
        sheet: RgbImage::from_pixel(SHEET_WIDTH, SHEET_HEIGHT, Rgb(BACKGROUND)),
        fidelity,
        inner_thickness,
        vertex_light,
        size_mm,
        flat_size_mm: rect.size,
        grid_size: [grid.width, grid.height],
        unrolled_light: Vec::new(),
        target: None,
        thickness_grid: Vec::new(),
        compared: Vec::new(),
    };
    let mut sheet = std::mem::take(&mut preview.sheet);
    draw_caption(&mut sheet, input, &preview, &thick);
    for (k, (view, title)) in
        [(View::Front, "Front (+z), lit from inside"), (View::BackSeam, "Back seam (-z)")]
            .into_iter()
            .enumerate()
    {
        let (x, y, w, h) = (k as u32 * 800, 130, 800, 520);
        let (ax, ay, aw, ah) = panel(&mut sheet, x, y, w, h, title);
        let img = render_lit(mesh, &preview.vertex_light, view, aw as usize, ah as usize, 2);
        imageops::overlay(&mut sheet, &img, ax as i64, ay as i64);
    }
    let grey = |v: f32| -> [u8; 3] {
        if v.is_finite() {
            [(v.clamp(0.0, 1.0) * 255.0).round() as u8; 3]
        } else {
            UNMEASURED
        }
    };
    let unrolled = grid_image(&light, &grid, grey);
    let (ax, ay, aw, ah) =
        panel(&mut sheet, 0, 650, 800, 310, "Unrolled wall, light through measured thickness");
    blit_fit(&mut sheet, &unrolled, ax, ay, aw, ah);
    let (ax, ay, aw, ah) = panel(&mut sheet, 800, 650, 800, 310, &target_title(&input.controls));
    match &target {
        Some(t) => blit_fit(&mut sheet, &grid_image(t, &grid, grey), ax, ay, aw, ah),
        None => draw_text(&mut sheet, ax as i64 + 10, ay as i64 + 10, "no image given", 2, DIM),
    }

    if input.compare.is_empty() {
        draw_area_distortion(&mut sheet, &ratios, &distortion, &grid);
    } else {
        preview.compared = draw_shape_distortions(&mut sheet, input.inner, input.compare);
    }

    let (tlo, thi) = finite_range(&thick).unwrap_or((optics.tmin as f32, optics.tmax as f32));
    let (tlo, thi) = if thi - tlo < 0.02 { (tlo - 0.01, thi + 0.01) } else { (tlo, thi) };
    let thick_img = grid_image(&thick, &grid, |v| {
        if v.is_finite() {
            sequential((v - tlo) / (thi - tlo))
        } else {
            UNMEASURED
        }
    });
    let (ax, ay, aw, ah) = panel(&mut sheet, 800, 960, 800, 320, "Measured wall thickness");
    blit_fit(&mut sheet, &thick_img, ax, ay, aw - 150, ah);
    let ticks: Vec<(f32, String)> = (0..=4)
        .map(|k| {
            let t = k as f32 / 4.0;
            (t, format!("{:.2} mm", tlo + t * (thi - tlo)))
        })
        .collect();
    scale_bar(&mut sheet, ax + aw - 140, ay, ah, sequential, &ticks, 0.0, 1.0);
    preview.sheet = sheet;
    preview.unrolled_light = light;
    preview.target = target;
    preview.thickness_grid = thick;
    preview
}

/// The bottom-left panel: the flattening's area distortion, log2 of the area ratio on a symmetric
/// range from the 1st/99th percentiles.
fn draw_area_distortion(sheet: &mut RgbImage, ratios: &[f64], distortion: &[f32], grid: &FlatGrid) {
    // Distortion: log2 of the area ratio, symmetric range from the 1st/99th percentiles.
    let mut logs: Vec<f64> = ratios.iter().filter(|r| **r > 0.0).map(|r| r.log2()).collect();
    logs.sort_by(f64::total_cmp);
    let pct = |p: f64| if logs.is_empty() { 0.0 } else { logs[((logs.len() - 1) as f64 * p) as usize] };
    let range = pct(0.01).abs().max(pct(0.99).abs()).max(0.02);
    let dist_img = grid_image(distortion, grid, |v| {
        if v.is_finite() {
            diverging((v as f64).log2() as f32 / range as f32)
        } else {
            PANEL
        }
    });
    let (ax, ay, aw, ah) = panel(sheet, 0, 960, 800, 320, "Flattening area distortion (flat / 3-D area)");
    blit_fit(sheet, &dist_img, ax, ay, aw - 150, ah);
    let ticks: Vec<(f32, String)> = [-1.0f32, -0.5, 0.0, 0.5, 1.0]
        .iter()
        .map(|&t| (t, format!("x{:.3}", 2f64.powf(t as f64 * range))))
        .collect();
    scale_bar(sheet, ax + aw - 140, ay, ah, |t| diverging(2.0 * t - 1.0), &ticks, -1.0, 1.0);
}

/// The bottom-left panel split in one strip per compared map: σ1/σ2 of each, on one scale from 1 to
/// the largest 99th percentile, so the map that keeps shapes shows as the darker strip.
fn draw_shape_distortions(sheet: &mut RgbImage, inner: &TriMesh, maps: &[MapToCompare]) -> Vec<ComparedMap> {
    let (x, y, w, h) = (0u32, 960u32, 800u32, 320u32);
    fill(sheet, x + 4, y + 4, w - 8, h - 8, PANEL);
    let per_face: Vec<Vec<f64>> = maps.iter().map(|m| sigma_ratios(inner, m.flat)).collect();
    let mut hi = 1.02f64;
    for r in &per_face {
        let mut v: Vec<f64> = r.iter().copied().filter(|x| x.is_finite()).collect();
        if !v.is_empty() {
            let k = ((v.len() - 1) as f64 * 0.99) as usize;
            hi = hi.max(*v.select_nth_unstable_by(k, f64::total_cmp).1);
        }
    }
    let strip = (h - 8) / maps.len().max(1) as u32;
    let mut out = Vec::new();
    for (k, (m, r)) in maps.iter().zip(&per_face).enumerate() {
        let grid = FlatGrid::new(m.rect, 400);
        let sigma = per_face_grid(&grid, inner, m.flat, r);
        let img = grid_image(&sigma, &grid, |v| {
            if v.is_finite() {
                sequential(((v as f64 - 1.0) / (hi - 1.0)) as f32)
            } else {
                PANEL
            }
        });
        // The report's order statistics, over the faces that have a value.
        let median = |v: &[f64]| Stats::of(v.iter().copied().filter(|x| x.is_finite()).collect()).median;
        let area_median = median(&area_ratios(inner, m.flat));
        let sigma_median = median(r);
        let sy = y + 4 + k as u32 * strip;
        // The caption font is Latin-1: σ is written s.
        let title = format!("{}: s1/s2 {sigma_median:.3}  area {area_median:.3}", m.name);
        draw_text(sheet, x as i64 + 12, sy as i64 + 6, &title, 2, TEXT);
        blit_fit(sheet, &img, x + 10, sy + 28, w - 170, strip - 32);
        out.push(ComparedMap {
            name: m.name.to_string(),
            sigma_ratio_median: sigma_median,
            area_ratio_median: area_median,
            grid_size: [grid.width, grid.height],
            sigma_grid: sigma,
        });
    }
    let ticks: Vec<(f32, String)> =
        (0..=4).map(|k| k as f32 / 4.0).map(|t| (t, format!("{:.2}", 1.0 + t as f64 * (hi - 1.0)))).collect();
    scale_bar(sheet, x + w - 150, y + 32, h - 42, sequential, &ticks, 0.0, 1.0);
    out
}

/// Comparison grid resolution: no finer than the image's mapped pixels nor the mesh's vertex spacing.
fn grid_long_side(rect: FlatRect, mesh: &TriMesh, image: Option<&GrayImage>) -> usize {
    let (l, d) = (rect.size[0], rect.size[1]);
    // About half the final mesh's vertices are on the outer wall, spread over L × D.
    let mesh_mm = (l * d / (mesh.vertex_count() as f64 / 2.0).max(1.0)).sqrt();
    let img_mm = image.map(|im| 1.0 / CoverFit::new(im.width, im.height, rect).alpha).unwrap_or(0.0);
    let px = mesh_mm.max(img_mm).max(1e-6);
    ((l.max(d) / px).round() as usize).clamp(32, MAX_GRID)
}

/// The target image over the grid as the mapping saw it: its cover-fit crop (or its contained whole,
/// plain beside it) averaged to grid pixels, grey normalised between the image's darkest and
/// brightest (as Eq. 3.8 does), then toned, with the plain border along the rims.
fn target_grid(img: &GrayImage, rect: FlatRect, grid: &FlatGrid, controls: &ImageControls) -> Vec<f32> {
    let fit = mapping::Cover::fit_as(controls.fit, img.width, img.height, rect.size);
    let (gmin, gmax) = mapping::grey_range(img).map_or((0.0, 1.0), |(lo, hi)| (lo as f32, hi as f32));
    let span = (gmax - gmin).max(1e-6);
    let (cw, ch) = (rect.size[0] * fit.alpha, rect.size[1] * fit.alpha);
    let crop = [(img.width as f64 - cw) / 2.0, (img.height as f64 - ch) / 2.0, cw, ch];
    let plain = match controls.plain {
        mapping::Plain::Thick => 0.0,
        mapping::Plain::Thin => 1.0,
    };
    let border_rows = (controls.border_mm / rect.size[1] * grid.height as f64) as usize;
    resample_area(img, crop, grid.width, grid.height)
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            let (x, y) = (i % grid.width, i / grid.width);
            let px = [
                crop[0] + (x as f64 + 0.5) / grid.width as f64 * cw,
                crop[1] + (y as f64 + 0.5) / grid.height as f64 * ch,
            ];
            if y < border_rows || y >= grid.height.saturating_sub(border_rows) || !fit.holds(px) {
                plain
            } else {
                controls.tone(((v - gmin) / span) as f64) as f32
            }
        })
        .collect()
}

/// The target panel's title: how the photo was fitted and toned.
fn target_title(c: &ImageControls) -> String {
    let mut t = match c.fit {
        mapping::Fit::Cover => "Target image, cover-fit crop".to_string(),
        mapping::Fit::Contain => "Target image, contained, plain beside".to_string(),
    };
    if c.negative || c.gamma != 1.0 || c.contrast != 1.0 {
        t.push_str(", toned");
    }
    t
}

fn finite_range(v: &[f32]) -> Option<(f32, f32)> {
    let mut it = v.iter().copied().filter(|x| x.is_finite());
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), x| (lo.min(x), hi.max(x))))
}

fn grid_image(v: &[f32], grid: &FlatGrid, colour: impl Fn(f32) -> [u8; 3]) -> RgbImage {
    RgbImage::from_fn(grid.width as u32, grid.height as u32, |x, y| {
        Rgb(colour(v[y as usize * grid.width + x as usize]))
    })
}

/// Draw a titled panel; returns the content area (x, y, w, h).
fn panel(sheet: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, title: &str) -> (u32, u32, u32, u32) {
    fill(sheet, x + 4, y + 4, w - 8, h - 8, PANEL);
    draw_text(sheet, x as i64 + 12, y as i64 + 10, title, 2, TEXT);
    (x + 10, y + 32, w - 20, h - 42)
}

fn fill(sheet: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, c: [u8; 3]) {
    for yy in y..(y + h).min(sheet.height()) {
        for xx in x..(x + w).min(sheet.width()) {
            sheet.put_pixel(xx, yy, Rgb(c));
        }
    }
}

/// Scale `img` to fit inside the box keeping its aspect, centred (nearest at ≥ 2×, else area-ish).
fn blit_fit(sheet: &mut RgbImage, img: &RgbImage, x: u32, y: u32, w: u32, h: u32) {
    let s = (w as f64 / img.width() as f64).min(h as f64 / img.height() as f64);
    let (nw, nh) = (((img.width() as f64 * s) as u32).max(1), ((img.height() as f64 * s) as u32).max(1));
    let filter = if s >= 2.0 { imageops::FilterType::Nearest } else { imageops::FilterType::Triangle };
    let scaled = imageops::resize(img, nw, nh, filter);
    imageops::overlay(sheet, &scaled, (x + (w - nw) / 2) as i64, (y + (h - nh) / 2) as i64);
}

/// A vertical colour bar (top = `t_top`) with tick labels to its right.
#[allow(clippy::too_many_arguments)]
fn scale_bar(
    sheet: &mut RgbImage,
    x: u32,
    y: u32,
    h: u32,
    colour: impl Fn(f32) -> [u8; 3],
    ticks: &[(f32, String)],
    t_bottom: f32,
    t_top: f32,
) {
    let (bar_y, bar_h) = (y + 8, h.saturating_sub(16).max(2));
    for k in 0..bar_h {
        let u = 1.0 - k as f32 / (bar_h - 1) as f32;
        fill(sheet, x, bar_y + k, 22, 1, colour(u));
    }
    for (t, label) in ticks {
        let u = (t - t_bottom) / (t_top - t_bottom);
        let ty = bar_y + ((1.0 - u) * (bar_h - 1) as f32).round() as u32;
        fill(sheet, x + 22, ty, 6, 1, TEXT);
        draw_text(sheet, x as i64 + 32, ty as i64 - CELL as i64 / 2, label, 1, TEXT);
    }
}

/// Caption lines: inputs, size, thickness, printer/material, score, what was not measured.
fn draw_caption(sheet: &mut RgbImage, input: &SheetInput, p: &Preview, thick_grid: &[f32]) {
    let l = input.labels;
    let o = input.optics;
    let mut lines: Vec<(String, [u8; 3])> = Vec::new();
    lines.push((
        format!(
            "mesh {}   surface {}   image {}",
            short(&l.mesh),
            short(&l.surface),
            l.image.as_deref().map(short).unwrap_or_else(|| "-".into())
        ),
        TEXT,
    ));
    let [sx, sy, sz] = p.size_mm;
    let measured = match finite_range(thick_grid) {
        Some((a, b)) => format!("wall {a:.2}-{b:.2} mm measured"),
        None => "wall not measured".into(),
    };
    lines.push((
        format!(
            "size {sx:.1} x {sy:.1} x {sz:.1} mm   flat {:.1} x {:.1} mm   {measured} (set {:.2}-{:.2})",
            p.flat_size_mm[0], p.flat_size_mm[1], o.tmin, o.tmax
        ),
        TEXT,
    ));
    lines.push((
        format!(
            "printer {}   material {}   transmission {:.2}/mm",
            l.printer.as_deref().unwrap_or("unknown"),
            l.material.as_deref().unwrap_or("unknown"),
            o.transmission_per_mm
        ),
        TEXT,
    ));
    let score = match (&p.fidelity, input.image.is_some()) {
        (Some(f), _) => format!(
            "fidelity  SSIM {:.3}   PSNR {:.1} dB   over {:.1}% of the wall",
            f.ssim,
            f.psnr_db,
            100.0 * f.coverage
        ),
        (None, true) => "fidelity  not scored: too little of the wall could be measured".into(),
        (None, false) => "fidelity  not scored: no target image given".into(),
    };
    lines.push((score, [255, 214, 120]));
    if let Some(s) = p.unmeasured_summary() {
        lines.push((s, UNMEASURED));
    }
    for (k, (text, c)) in lines.iter().enumerate() {
        let scale = if text_width(text, 2) <= SHEET_WIDTH - 24 { 2 } else { 1 };
        draw_text(sheet, 12, 8 + 24 * k as i64, text, scale, *c);
    }
}

/// A file name without its directories, cut to 40 characters.
fn short(name: &str) -> String {
    let base = std::path::Path::new(name).file_name().and_then(|s| s.to_str()).unwrap_or(name);
    if base.chars().count() > 40 {
        base.chars().take(37).collect::<String>() + "..."
    } else {
        base.to_string()
    }
}
