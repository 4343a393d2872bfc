//! Socket fittings (issue 14): a ring of the lamp holder's bore at the axis, joined to one rim by
//! spokes, built onto the shell so that shade and fitting are one closed solid.
//!
//! The spider lies beyond the rim: its outer face is the solid's extreme plane (printed first, flat on
//! the plate), so no wall is cut. The rim's outer loop rises straight to that plane, the windows
//! between the spokes rise from the inner loop, the spokes' undersides join the inner loop where they
//! meet it, and the two flat faces are constrained Delaunay triangulations (spade) of those loops.
//!
//! Architecture invariant: every fitting edge that lies on a wall's rim is that rim's edge between
//! two of its own vertices, so the solid is watertight without a boolean operation; the checker's
//! genus of a solid with a fitting is 1 + spokes (each window between two spokes is a hole).

use super::{LithoError, SettingError};
use crate::mesh::TriMesh;
use std::f64::consts::PI;

/// Which rim of the shade (along its axis, in the paper's frame) a fitting or the plate is on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rim {
    /// The upper rim (+y in the paper's frame; +z for a CAD shade standing on z).
    #[default]
    Top,
    /// The lower rim.
    Bottom,
}

impl Rim {
    /// The other rim.
    pub fn opposite(self) -> Self {
        match self {
            Rim::Top => Rim::Bottom,
            Rim::Bottom => Rim::Top,
        }
    }
}

setting_words!(Rim, "rim", { Top => "top", Bottom => "bottom" });

/// The lamp holder a fitting is made for, or a ring of any bore.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Socket {
    /// Edison screw E27: the bore clears the holder's shade-ring thread.
    E27,
    /// Edison screw E14.
    E14,
    /// GU10 bi-pin: holders carry no shade ring, so the ring sits on the lamp's cap.
    Gu10,
    /// A bore of this many mm.
    Ring(f64),
}

/// Bore of an E27 fitting, mm: the clearance hole a shade ring clamps on an E27 holder's ~40 mm
/// thread (the public OpenSCAD shade designs use 42).
pub(crate) const E27_BORE_MM: f64 = 42.0;
/// Bore of an E14 fitting, mm (shade-ring thread of E14 holders, as the same designs use).
pub(crate) const E14_BORE_MM: f64 = 28.0;
/// Bore of a GU10 fitting, mm: over the lamp's cap, trapped by its 50 mm face.
pub(crate) const GU10_BORE_MM: f64 = 25.0;

impl Socket {
    /// The bore diameter in mm.
    pub fn bore_mm(self) -> f64 {
        match self {
            Socket::E27 => E27_BORE_MM,
            Socket::E14 => E14_BORE_MM,
            Socket::Gu10 => GU10_BORE_MM,
            Socket::Ring(d) => d,
        }
    }
}

impl std::str::FromStr for Socket {
    type Err = SettingError;
    fn from_str(s: &str) -> Result<Self, SettingError> {
        match s {
            "e27" => Ok(Socket::E27),
            "e14" => Ok(Socket::E14),
            "gu10" => Ok(Socket::Gu10),
            _ => {
                let d = s.strip_prefix("ring:").ok_or_else(|| {
                    SettingError(format!("unknown fitting `{s}` (known: none, e27, e14, gu10, ring:D)"))
                })?;
                match d.parse::<f64>() {
                    Ok(d) if d.is_finite() && d > 0.0 => Ok(Socket::Ring(d)),
                    _ => Err(SettingError(format!(
                        "`{s}`: a ring's bore must be a positive number of mm, as in ring:30"
                    ))),
                }
            }
        }
    }
}

impl std::fmt::Display for Socket {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Socket::E27 => f.write_str("e27"),
            Socket::E14 => f.write_str("e14"),
            Socket::Gu10 => f.write_str("gu10"),
            Socket::Ring(d) => write!(f, "ring:{d}"),
        }
    }
}

impl serde::Serialize for Socket {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Socket {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Default number of spokes.
pub const DEFAULT_SPOKES: u32 = 3;
/// Default spoke width, mm.
pub const DEFAULT_SPOKE_WIDTH_MM: f64 = 6.0;
/// Default radial width of the ring around the bore, mm.
pub(crate) const DEFAULT_HUB_WIDTH_MM: f64 = 5.0;
/// Default thickness of the spider (ring and spokes) along the axis, mm.
pub(crate) const DEFAULT_THICKNESS_MM: f64 = 3.0;

/// Everything that shapes a fitting.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FittingSpec {
    /// The holder it is made for.
    pub socket: Socket,
    /// Bore diameter, mm (the socket's unless overridden).
    pub bore_mm: f64,
    /// The rim the spokes join.
    pub rim: Rim,
    /// Number of spokes, 1..=12.
    pub spokes: u32,
    /// Spoke width, mm.
    pub spoke_width_mm: f64,
    /// Radial width of the ring around the bore, mm.
    pub hub_width_mm: f64,
    /// Thickness of the spider along the axis, mm.
    pub thickness_mm: f64,
}

impl FittingSpec {
    /// A fitting for `socket` on the top rim with the default spokes, ring and thickness.
    pub fn new(socket: Socket) -> Self {
        Self {
            socket,
            bore_mm: socket.bore_mm(),
            rim: Rim::Top,
            spokes: DEFAULT_SPOKES,
            spoke_width_mm: DEFAULT_SPOKE_WIDTH_MM,
            hub_width_mm: DEFAULT_HUB_WIDTH_MM,
            thickness_mm: DEFAULT_THICKNESS_MM,
        }
    }

    /// Check the numbers make a fitting at all (whether it fits the rim is checked when built).
    pub fn validate(&self) -> Result<(), SettingError> {
        positive_mm("the fitting's bore", self.bore_mm)?;
        positive_mm("the fitting's spoke width", self.spoke_width_mm)?;
        positive_mm("the fitting's ring width", self.hub_width_mm)?;
        positive_mm("the fitting's thickness", self.thickness_mm)?;
        if !(1..=12).contains(&self.spokes) {
            return Err(SettingError(format!("a fitting has 1 to 12 spokes, got {}", self.spokes)));
        }
        Ok(())
    }
}

/// What was built, for the report.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FittingReport {
    /// The spec it was built from.
    pub spec: FittingSpec,
    /// Distance from the axis to the rim's inner wall at its closest, mm.
    pub rim_inner_radius_mm: f64,
    /// Thickness of the spider along the axis at its thinnest (the spec's, or more where the outer
    /// wall's rim stands higher than the inner's), mm.
    pub spider_thickness_mm: f64,
    /// Genus the closed solid has with this fitting (1 + spokes).
    pub genus: u32,
    /// Vertices and faces the fitting added.
    pub vertices: usize,
    /// Faces the fitting added.
    pub faces: usize,
}

/// The rim's height may vary by this much, mm: the spider's faces are flat.
pub(crate) const FLAT_RIM_MM: f64 = 0.5;
/// The spider's face keeps at least this much of the rim's wall across, mm.
const MIN_RING_MM: f64 = 0.8;
/// Spokes shorter than this (hub to rim), mm, leave no window worth the name.
const MIN_SPOKE_MM: f64 = 2.0;
/// Chord length of the bore and hub circles, mm (sagitta under 2 µm on a 21 mm radius).
const ARC_STEP_MM: f64 = 0.5;

/// One open rim of the closed shell, seen from beyond it: 2-D (z, x) and the height h along the axis
/// away from the shade. That frame is right-handed for the top rim and mirrored for the bottom one,
/// so faces are wound for the top and turned over at the end for the bottom ([`RimFrame::finish`]).
struct RimFrame {
    /// +1 for the top rim, −1 for the bottom.
    s: f64,
    /// The rim's inner-wall vertices, counter-clockwise in 2-D; vertex v + n is the outer wall's.
    ids: Vec<u32>,
    inner2: Vec<[f64; 2]>,
    inner_h: Vec<f64>,
    outer2: Vec<[f64; 2]>,
    outer_h: Vec<f64>,
    /// The axis: the area centroid of the inner loop.
    centre: [f64; 2],
}

fn signed_area(pts: &[[f64; 2]]) -> f64 {
    (0..pts.len())
        .map(|k| {
            let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// A rim too short to fit anything to: it has this many vertices.
#[derive(Debug, thiserror::Error)]
#[error("the rim has {0} vertices, fewer than three")]
struct ShortRim(usize);

impl RimFrame {
    fn new(solid: &TriMesh, rim: &[u32], n: u32, side: Rim) -> Result<Self, ShortRim> {
        let s = match side {
            Rim::Top => 1.0,
            Rim::Bottom => -1.0,
        };
        if rim.len() < 3 {
            return Err(ShortRim(rim.len()));
        }
        let flat = |v: u32| {
            let p = solid.positions[v as usize];
            [p[2], p[0]]
        };
        let height = |v: u32| s * solid.positions[v as usize][1];
        let mut ids = rim.to_vec();
        let mut inner2: Vec<[f64; 2]> = ids.iter().map(|&v| flat(v)).collect();
        if signed_area(&inner2) < 0.0 {
            ids.reverse();
            inner2.reverse();
        }
        let area = signed_area(&inner2);
        let mut c = [0.0; 2];
        for k in 0..ids.len() {
            let (a, b) = (inner2[k], inner2[(k + 1) % ids.len()]);
            let w = a[0] * b[1] - b[0] * a[1];
            c[0] += (a[0] + b[0]) * w;
            c[1] += (a[1] + b[1]) * w;
        }
        Ok(Self {
            s,
            inner_h: ids.iter().map(|&v| height(v)).collect(),
            outer2: ids.iter().map(|&v| flat(v + n)).collect(),
            outer_h: ids.iter().map(|&v| height(v + n)).collect(),
            centre: c.map(|x| x / (6.0 * area)),
            inner2,
            ids,
        })
    }

    fn world(&self, q: [f64; 2], h: f64) -> [f64; 3] {
        [q[1], self.s * h, q[0]]
    }

    /// The heights of the inner loop (lowest, highest) and of the whole rim (highest).
    fn heights(&self) -> (f64, f64, f64) {
        let (lo, hi) =
            self.inner_h.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &h| (a.min(h), b.max(h)));
        (lo, hi, hi.max(self.outer_h.iter().copied().fold(f64::NEG_INFINITY, f64::max)))
    }

    /// Wind faces made in this frame for the solid.
    fn finish(&self, tris: &mut [[u32; 3]]) {
        if self.s < 0.0 {
            for t in tris {
                t.swap(1, 2);
            }
        }
    }
}

/// A wall between a loop's bottom and top copies `(bottom, top)`, the solid on the left of the loop's
/// direction (seen from +h).
fn wall(tris: &mut Vec<[u32; 3]>, lp: &[(u32, u32)]) {
    for i in 0..lp.len() {
        let ((a, at), (b, bt)) = (lp[i], lp[(i + 1) % lp.len()]);
        tris.push([a, b, bt]);
        tris.push([a, bt, at]);
    }
}

/// Add a fitting to `solid`, whose rim `rim` (inner-wall vertices in order; vertex v + `n` is the
/// outer wall's vertex beside v) is still open. Coordinates are the paper's frame (axis +y).
pub fn attach(
    solid: &mut TriMesh,
    rim: &[u32],
    n: u32,
    spec: &FittingSpec,
) -> Result<FittingReport, LithoError> {
    spec.validate().map_err(|e| LithoError::InvalidParams(e.0))?;
    let bad = |m: String| {
        LithoError::InvalidParams(format!("{} fitting on the {} rim: {m}", spec.socket, spec.rim))
    };
    let frame = RimFrame::new(solid, rim, n, spec.rim).map_err(|e| bad(e.to_string()))?;
    let RimFrame { ids, inner2, inner_h, outer2, centre: c, .. } = &frame;
    let cols = ids.len();
    let (hlo, hhi, rim_top) = frame.heights();
    if hhi - hlo > FLAT_RIM_MM {
        return Err(bad(format!(
            "the rim is not flat: its height varies by {:.2} mm (at most {FLAT_RIM_MM} mm)",
            hhi - hlo
        )));
    }
    let base = inner_h.iter().sum::<f64>() / cols as f64;
    let top = rim_top + spec.thickness_mm;
    let dist = |p: [f64; 2]| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt();
    let rim_r = inner2.iter().map(|&p| dist(p)).fold(f64::INFINITY, f64::min);
    let (bore_r, hub_r) = (spec.bore_mm / 2.0, spec.bore_mm / 2.0 + spec.hub_width_mm);
    if rim_r < hub_r + MIN_SPOKE_MM {
        return Err(bad(format!(
            "the rim's opening (radius {rim_r:.1} mm) is too small for a ring of radius {hub_r:.1} mm \
             (bore {} mm + ring {} mm) and spokes of at least {MIN_SPOKE_MM} mm",
            spec.bore_mm, spec.hub_width_mm
        )));
    }
    let k_spokes = spec.spokes as usize;
    let half = spec.spoke_width_mm / 2.0;
    if half >= 0.9 * hub_r * (PI / k_spokes as f64).min(PI / 2.0).sin() {
        return Err(bad(format!(
            "{} spokes of {} mm do not fit side by side around a ring of radius {hub_r:.1} mm",
            spec.spokes, spec.spoke_width_mm
        )));
    }
    let delta = (half / hub_r).asin();
    let along = (hub_r * hub_r - half * half).sqrt();
    // Spokes start at the back (−z), where the seam is, and go round evenly.
    let phi = |j: usize| PI + 2.0 * PI * j as f64 / k_spokes as f64;
    let dir = |a: f64| [a.cos(), a.sin()];
    // Where each side of each spoke meets the rim: the first crossing along the side's line, snapped to
    // the nearer rim vertex so the rim's edges stay whole.
    let mut ends = Vec::with_capacity(2 * k_spokes);
    for j in 0..k_spokes {
        let (d, e) = (dir(phi(j)), dir(phi(j) + PI / 2.0));
        for sigma in [-1.0, 1.0] {
            let o = [c[0] + sigma * half * e[0], c[1] + sigma * half * e[1]];
            let mut best: Option<(f64, usize)> = None;
            for k in 0..cols {
                let (a, b) = (inner2[k], inner2[(k + 1) % cols]);
                let ab = [b[0] - a[0], b[1] - a[1]];
                let den = d[0] * ab[1] - d[1] * ab[0];
                if den.abs() < 1e-15 {
                    continue;
                }
                let ao = [a[0] - o[0], a[1] - o[1]];
                let t = (ao[0] * ab[1] - ao[1] * ab[0]) / den;
                let u = (ao[0] * d[1] - ao[1] * d[0]) / den;
                if (0.0..=1.0).contains(&u) && t > along && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, if u < 0.5 { k } else { (k + 1) % cols }));
                }
            }
            let Some((_, k)) = best else {
                return Err(bad(format!("spoke {} does not reach the rim", j + 1)));
            };
            ends.push(k);
        }
    }
    // ends = [a0, b0, a1, b1, ...] must run once round the rim in order, each spoke and window
    // holding at least one rim edge.
    let offset = |k: usize| (k + cols - ends[0]) % cols;
    if !(1..ends.len()).all(|i| offset(ends[i]) > offset(ends[i - 1])) {
        return Err(bad(format!(
            "{} spokes of {} mm are too wide or too many for this rim ({} vertices round)",
            spec.spokes, spec.spoke_width_mm, cols
        )));
    }

    let arc = |from: usize, to: usize| -> Vec<usize> {
        let len = (to + cols - from) % cols;
        (0..=len).map(|i| (from + i) % cols).collect()
    };
    // Window j runs along the rim from spoke j's + side to spoke j+1's − side.
    let windows: Vec<Vec<usize>> =
        (0..k_spokes).map(|j| arc(ends[2 * j + 1], ends[(2 * j + 2) % ends.len()])).collect();
    let mut in_window = vec![false; cols];
    for &k in windows.iter().flatten() {
        in_window[k] = true;
    }

    let mut positions = std::mem::take(&mut solid.positions);
    let first_new = positions.len();
    let mut push = |q: [f64; 2], h: f64| {
        positions.push(frame.world(q, h));
        (positions.len() - 1) as u32
    };
    let outer_top: Vec<u32> = (0..cols).map(|k| push(outer2[k], top)).collect();
    // The windows' edge on the spider's face: above the rim's inner loop, moved in where the wall
    // has less than MIN_RING_MM across there (a wall that meets the rim lying flat, as a drum's top
    // ring does, has its outer loop right above the inner one).
    let window_edge: Vec<[f64; 2]> = (0..cols)
        .map(|k| {
            let (ri, ro) = (dist(inner2[k]), dist(outer2[k]));
            let inward = (MIN_RING_MM - (ro - ri)).max(0.0);
            let f = (ri - inward).max(0.0) / ri.max(1e-12);
            [c[0] + (inner2[k][0] - c[0]) * f, c[1] + (inner2[k][1] - c[1]) * f]
        })
        .collect();
    let inner_top: Vec<Option<u32>> =
        (0..cols).map(|k| in_window[k].then(|| push(window_edge[k], top))).collect();
    // Hub arcs, one per window: from spoke j's + side to spoke j+1's − side, counter-clockwise;
    // each point as (bottom, top, 2-D).
    let mut hub_arcs: Vec<Vec<(u32, u32, [f64; 2])>> = Vec::with_capacity(k_spokes);
    for j in 0..k_spokes {
        let (a0, a1) = (phi(j) + delta, phi(j) + 2.0 * PI / k_spokes as f64 - delta);
        let steps = (((a1 - a0) * hub_r / ARC_STEP_MM).ceil() as usize).max(1);
        let arc = (0..=steps)
            .map(|i| {
                let a = a0 + (a1 - a0) * i as f64 / steps as f64;
                let q = [c[0] + hub_r * a.cos(), c[1] + hub_r * a.sin()];
                (push(q, base), push(q, top), q)
            })
            .collect();
        hub_arcs.push(arc);
    }
    let bore_n = ((2.0 * PI * bore_r / ARC_STEP_MM).ceil() as usize).max(64);
    let bore: Vec<(u32, u32, [f64; 2])> = (0..bore_n)
        .map(|i| {
            let a = 2.0 * PI * i as f64 / bore_n as f64;
            let q = [c[0] + bore_r * a.cos(), c[1] + bore_r * a.sin()];
            (push(q, base), push(q, top), q)
        })
        .collect();

    let mut tris: Vec<[u32; 3]> = Vec::new();
    let outer_loop: Vec<(u32, u32)> = (0..cols).map(|k| (ids[k] + n, outer_top[k])).collect();
    wall(&mut tris, &outer_loop);
    let bore_loop: Vec<(u32, u32)> = bore.iter().rev().map(|&(b, t, _)| (b, t)).collect();
    wall(&mut tris, &bore_loop);
    let mut top_loops: Vec<Vec<(u32, [f64; 2])>> = vec![
        (0..cols).map(|k| (outer_top[k], outer2[k])).collect(),
        bore.iter().map(|&(_, t, q)| (t, q)).collect(),
    ];
    let mut outline: Vec<(u32, [f64; 2])> = Vec::new();
    for j in 0..k_spokes {
        let (a, b, window) = (ends[2 * j], ends[2 * j + 1], &windows[j]);
        // The window's wall, clockwise (the solid is outside it): along the hub, then back along the rim.
        let mut lp: Vec<(u32, u32)> = hub_arcs[j].iter().map(|&(b, t, _)| (b, t)).collect();
        lp.extend(window.iter().rev().map(|&k| (ids[k], inner_top[k].expect("window vertex"))));
        wall(&mut tris, &lp);
        let mut hole: Vec<(u32, [f64; 2])> =
            window.iter().map(|&k| (inner_top[k].expect("window vertex"), window_edge[k])).collect();
        hole.extend(hub_arcs[j].iter().rev().map(|&(_, t, q)| (t, q)));
        top_loops.push(hole);
        // The spider's underside: spoke j's end along the rim, then the hub to the next spoke.
        outline.extend(arc(a, b).into_iter().map(|k| (ids[k], inner2[k])));
        outline.extend(hub_arcs[j].iter().map(|&(b, _, q)| (b, q)));
    }
    let top_face = triangulate(&top_loops).map_err(|m| bad(format!("the spider's face: {m}")))?;
    tris.extend(top_face);
    let bottom_loops = vec![outline, bore.iter().map(|&(b, _, q)| (b, q)).collect()];
    let under = triangulate(&bottom_loops).map_err(|m| bad(format!("the spider's underside: {m}")))?;
    tris.extend(under.into_iter().map(|[a, b, c]| [a, c, b]));
    frame.finish(&mut tris);
    let vertices = positions.len() - first_new;
    solid.positions = positions;
    let faces = tris.len();
    solid.triangles.extend(tris);
    Ok(FittingReport {
        spec: *spec,
        rim_inner_radius_mm: rim_r,
        spider_thickness_mm: top - hhi,
        genus: 1 + spec.spokes,
        vertices,
        faces,
    })
}

/// Default thickness of a brim (the flat foot ring) along the axis, mm.
pub const DEFAULT_BRIM_THICKNESS_MM: f64 = 2.0;

/// A flat foot ring on a rim: the walls continue `thickness_mm` beyond the rim, and the outer one
/// steps out by `width_mm`, so the shade stands (and prints) on a flat ring.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BrimSpec {
    /// How far the ring reaches out beyond the outer wall, mm.
    pub width_mm: f64,
    /// Thickness along the axis, mm.
    pub thickness_mm: f64,
    /// The rim it is on.
    pub rim: Rim,
}

impl BrimSpec {
    /// Check the numbers.
    pub fn validate(&self) -> Result<(), SettingError> {
        positive_mm("the brim's width", self.width_mm)?;
        positive_mm("the brim's thickness", self.thickness_mm)
    }
}

fn positive_mm(what: &str, v: f64) -> Result<(), SettingError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(SettingError(format!("{what} must be a positive number of mm, got {v}")))
    }
}

/// Add a brim to `solid` on its open rim `rim` (as for [`attach`]). Returns the vertices added.
pub(crate) fn attach_brim(
    solid: &mut TriMesh,
    rim: &[u32],
    n: u32,
    spec: &BrimSpec,
) -> Result<usize, LithoError> {
    let bad = |m: String| LithoError::InvalidParams(format!("brim on the {} rim: {m}", spec.rim));
    spec.validate().map_err(|e| bad(e.0))?;
    let frame = RimFrame::new(solid, rim, n, spec.rim).map_err(|e| bad(e.to_string()))?;
    let (_, _, rim_top) = frame.heights();
    let foot = rim_top + spec.thickness_mm;
    let c = frame.centre;
    let cols = frame.ids.len();
    let out: Vec<[f64; 2]> = frame
        .outer2
        .iter()
        .map(|&p| {
            let d = [p[0] - c[0], p[1] - c[1]];
            let l = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-12);
            [p[0] + d[0] / l * spec.width_mm, p[1] + d[1] / l * spec.width_mm]
        })
        .collect();
    let first = solid.positions.len();
    let mut push = |p: [f64; 3]| {
        solid.positions.push(p);
        (solid.positions.len() - 1) as u32
    };
    // F: the ring's outer edge at the outer rim's height; the foot's copies of F and of the inner loop.
    let ring: Vec<u32> = (0..cols).map(|k| push(frame.world(out[k], frame.outer_h[k]))).collect();
    let ring_foot: Vec<u32> = (0..cols).map(|k| push(frame.world(out[k], foot))).collect();
    let inner_foot: Vec<u32> = (0..cols).map(|k| push(frame.world(frame.inner2[k], foot))).collect();
    let (inner, outer): (Vec<u32>, Vec<u32>) = frame.ids.iter().map(|&v| (v, v + n)).unzip();
    let mut tris = Vec::with_capacity(8 * cols);
    for k in 0..cols {
        let k1 = (k + 1) % cols;
        // The ring's face toward the shade (clockwise seen from beyond the rim), then the foot.
        tris.push([outer[k], outer[k1], ring[k1]]);
        tris.push([outer[k], ring[k1], ring[k]]);
        tris.push([inner_foot[k], ring_foot[k], ring_foot[k1]]);
        tris.push([inner_foot[k], ring_foot[k1], inner_foot[k1]]);
    }
    wall(&mut tris, &(0..cols).map(|k| (ring[k], ring_foot[k])).collect::<Vec<_>>());
    // The inner wall's continuation: the solid is outside the inner loop, so walk it clockwise.
    wall(&mut tris, &(0..cols).rev().map(|k| (inner[k], inner_foot[k])).collect::<Vec<_>>());
    frame.finish(&mut tris);
    solid.triangles.extend(tris);
    Ok(solid.positions.len() - first)
}

/// Triangles (counter-clockwise) of the region the loops bound, by even–odd rule: a constrained
/// Delaunay triangulation of their vertices and edges, adding no vertex, faces outside dropped.
fn triangulate(loops: &[Vec<(u32, [f64; 2])>]) -> Result<Vec<[u32; 3]>, String> {
    use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};
    let mut cdt: ConstrainedDelaunayTriangulation<Point2<f64>> = ConstrainedDelaunayTriangulation::new();
    let mut id_of: Vec<u32> = Vec::new();
    let mut handles = Vec::with_capacity(loops.len());
    for lp in loops {
        let mut hs = Vec::with_capacity(lp.len());
        for &(id, p) in lp {
            let h = cdt.insert(Point2::new(p[0], p[1])).map_err(|e| format!("{e:?}"))?;
            if h.index() < id_of.len() {
                return Err(format!("two outline points coincide at ({:.3}, {:.3})", p[0], p[1]));
            }
            id_of.push(id);
            hs.push(h);
        }
        handles.push(hs);
    }
    for hs in &handles {
        for i in 0..hs.len() {
            let (a, b) = (hs[i], hs[(i + 1) % hs.len()]);
            if !cdt.can_add_constraint(a, b) {
                return Err("its outlines cross".into());
            }
            cdt.add_constraint(a, b);
        }
    }
    // Inside or outside by crossings: walk the faces out from the hull, flipping at each outline edge.
    // (A centroid test fails on the slivers that nearly collinear outline points leave.)
    let mut inside: Vec<Option<bool>> = vec![None; cdt.num_all_faces()];
    let mut queue = std::collections::VecDeque::new();
    for f in cdt.inner_faces() {
        for e in f.adjacent_edges() {
            if e.rev().face().is_outer() && inside[f.fix().index()].is_none() {
                inside[f.fix().index()] = Some(e.is_constraint_edge());
                queue.push_back(f.fix());
            }
        }
    }
    while let Some(fix) = queue.pop_front() {
        let f = cdt.face(fix);
        let here = inside[fix.index()].expect("queued faces are classified");
        for e in f.adjacent_edges() {
            if let Some(g) = e.rev().face().as_inner() {
                if inside[g.fix().index()].is_none() {
                    inside[g.fix().index()] = Some(here != e.is_constraint_edge());
                    queue.push_back(g.fix());
                }
            }
        }
    }
    let mut tris = Vec::new();
    for f in cdt.inner_faces() {
        if inside[f.fix().index()] != Some(true) {
            continue;
        }
        let vs = f.vertices();
        let p = vs.map(|v| {
            let q = v.position();
            [q.x, q.y]
        });
        let ids = vs.map(|v| id_of[v.fix().index()]);
        let cross = (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[1][1] - p[0][1]) * (p[2][0] - p[0][0]);
        tris.push(if cross >= 0.0 { ids } else { [ids[0], ids[2], ids[1]] });
    }
    Ok(tris)
}
