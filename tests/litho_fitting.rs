//! Issue 14: a socket fitting is part of the one closed solid, its bore is the configured diameter,
//! the slicer prints it first, flat on the plate; the photo's tone, fit and border change the mapped
//! thickness as they say.

use lampshade::litho::fitting::{FittingSpec, Rim, Socket};
use lampshade::litho::image::GrayImage;
use lampshade::litho::mapping::{Fit, ImageControls, Plain};
use lampshade::litho::{self, Lithophane, Params};
use lampshade::mesh::{intersect, shapes, topology, TriMesh};
use lampshade::slice::profile::{PrinterProfile, Profiles};
use lampshade::slice::{slice_mesh, SliceOptions};

/// A photo with detail both ways: a horizontal ramp with a darker band across the middle.
fn photo(w: u32, h: u32) -> GrayImage {
    let pixels = (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| {
                let band = if (y as f32 / h as f32 - 0.5).abs() < 0.15 { 0.3 } else { 0.0 };
                (x as f32 / (w - 1) as f32 * 0.9 + 0.1 - band).clamp(0.0, 1.0)
            })
        })
        .collect();
    GrayImage { width: w, height: h, pixels }
}

fn params(fitting: Option<FittingSpec>) -> Params {
    Params { spacing_mm: Some(1.0), fitting, ..Params::default() }
}

/// The points where the plane y = `y` cuts the solid's faces, as segments in (x, z).
fn section(m: &TriMesh, y: f64) -> Vec<[[f64; 2]; 2]> {
    let mut out = Vec::new();
    for f in 0..m.face_count() {
        let c = m.corners(f);
        let mut pts = Vec::new();
        for (a, b) in [(c[0], c[1]), (c[1], c[2]), (c[2], c[0])] {
            if (a[1] - y) * (b[1] - y) < 0.0 {
                let t = (y - a[1]) / (b[1] - a[1]);
                pts.push([a[0] + t * (b[0] - a[0]), a[2] + t * (b[2] - a[2])]);
            }
        }
        if pts.len() == 2 {
            out.push([pts[0], pts[1]]);
        }
    }
    out
}

/// Closest and farthest distance from the axis (x = z = 0) of a segment.
fn radial_range(s: &[[f64; 2]; 2]) -> (f64, f64) {
    let [a, b] = *s;
    let d = [b[0] - a[0], b[1] - a[1]];
    let t = (-(a[0] * d[0] + a[1] * d[1]) / (d[0] * d[0] + d[1] * d[1]).max(1e-30)).clamp(0.0, 1.0);
    let r = |p: [f64; 2]| (p[0] * p[0] + p[1] * p[1]).sqrt();
    (r([a[0] + t * d[0], a[1] + t * d[1]]), r(a).max(r(b)))
}

/// Everything the issue asks of a solid with a fitting.
fn assert_fitted(lit: &Lithophane, spec: &FittingSpec) {
    let m = &lit.mesh;
    let edges = topology::edge_report(m);
    assert!(
        edges.is_closed_manifold(),
        "{}: {} open, {} non-manifold, {} misoriented edges",
        spec.socket,
        edges.boundary_edges.len(),
        edges.nonmanifold_edges.len(),
        edges.misoriented_edges.len()
    );
    assert_eq!(topology::face_components(m), 1, "{}: the fitting is a separate body", spec.socket);
    // Genus 1 + spokes: χ = 2 − 2g.
    assert_eq!(topology::euler_characteristic(m), -2 * spec.spokes as i64, "{}", spec.socket);
    assert!(m.signed_volume() > 0.0, "faces point inward");
    let hits = intersect::self_intersections(m, 10);
    assert!(hits.is_empty(), "{}: {} intersecting face pairs", spec.socket, hits.len());
    let report = lit.report.fitting.as_ref().expect("fitting report");
    assert_eq!(report.genus, 1 + spec.spokes);
    assert_eq!(lit.report.plate_rim, spec.rim);

    // The bore, measured on a section through the middle of the spider: nothing of the solid comes
    // closer to the axis than the bore's radius, and the bore's wall is at that radius.
    let (lo, hi) = m.bounds().unwrap();
    let y = match spec.rim {
        Rim::Top => hi[1] - spec.thickness_mm / 2.0,
        Rim::Bottom => lo[1] + spec.thickness_mm / 2.0,
    };
    let cut = section(m, y);
    let r = spec.bore_mm / 2.0;
    let nearest = cut.iter().map(|s| radial_range(s).0).fold(f64::INFINITY, f64::min);
    let bore_wall: Vec<(f64, f64)> = cut.iter().map(radial_range).filter(|&(a, _)| a < r + 1.0).collect();
    assert!(!bore_wall.is_empty(), "{}: no bore wall at y = {y}", spec.socket);
    let farthest = bore_wall.iter().map(|&(_, b)| b).fold(0.0, f64::max);
    assert!(
        (2.0 * nearest - spec.bore_mm).abs() <= 0.1 && (2.0 * farthest - spec.bore_mm).abs() <= 0.1,
        "{}: bore {:.3}..{:.3} mm, configured {} mm",
        spec.socket,
        2.0 * nearest,
        2.0 * farthest,
        spec.bore_mm
    );
}

#[test]
fn each_fitting_is_one_closed_solid_with_its_bore() {
    let img = photo(120, 60);
    let cylinder = shapes::cylinder(45.0, 60.0, 96, 8);
    let cone = shapes::cone(55.0, 38.0, 70.0, 96, 10);
    let cases = [
        (&cylinder, Socket::E27, Rim::Top, 3),
        (&cylinder, Socket::E14, Rim::Bottom, 4),
        (&cone, Socket::Gu10, Rim::Top, 5),
        (&cone, Socket::Ring(30.0), Rim::Bottom, 3),
        (&cylinder, Socket::Ring(12.5), Rim::Top, 6),
    ];
    for (surface, socket, rim, spokes) in cases {
        let spec = FittingSpec { rim, spokes, ..FittingSpec::new(socket) };
        let lit =
            litho::generate(surface, &img, &params(Some(spec))).unwrap_or_else(|e| panic!("{socket}: {e}"));
        assert_fitted(&lit, &spec);
    }
}

#[test]
fn the_socket_names_give_their_bores() {
    assert_eq!("e27".parse::<Socket>().unwrap().bore_mm(), 42.0);
    assert_eq!("e14".parse::<Socket>().unwrap().bore_mm(), 28.0);
    assert_eq!("gu10".parse::<Socket>().unwrap().bore_mm(), 25.0);
    assert_eq!("ring:31.5".parse::<Socket>().unwrap().bore_mm(), 31.5);
    for bad in ["e26", "ring:", "ring:-3", "ring:abc"] {
        assert!(bad.parse::<Socket>().is_err(), "{bad} parsed");
    }
}

#[test]
fn a_fitting_that_cannot_fit_is_an_error_naming_why() {
    let img = photo(60, 30);
    // A 20 mm opening cannot take an E27 ring (42 mm bore).
    let narrow = shapes::cylinder(10.0, 30.0, 64, 4);
    let e = litho::generate(&narrow, &img, &params(Some(FittingSpec::new(Socket::E27)))).unwrap_err();
    assert!(e.to_string().contains("too small"), "{e}");
    // Twelve 15 mm spokes do not fit round a 26 mm ring.
    let wide = shapes::cylinder(45.0, 30.0, 96, 4);
    let spec = FittingSpec { spokes: 12, spoke_width_mm: 15.0, ..FittingSpec::new(Socket::E27) };
    let e = litho::generate(&wide, &img, &params(Some(spec))).unwrap_err();
    assert!(e.to_string().contains("spokes"), "{e}");
}

/// The sliced part's layers' lit areas, with the shade's `plate` rim on the plate.
fn lit_areas(lit: &Lithophane, plate: Rim) -> (Vec<f64>, TriMesh) {
    let mut mesh = lit.mesh.clone();
    lampshade::slice::upright::stand_for_print(&mut mesh, plate);
    let printer = PrinterProfile {
        name: "test 0.1 mm".into(),
        resolution_px: [1400, 1400],
        display_mm: [140.0, 140.0],
        z_max_mm: 200.0,
        mirror_x: true,
        mirror_y: false,
        format: lampshade::slice::format::Format::Goo,
        format_version: None,
    };
    let profiles = Profiles::builtin();
    let material = profiles.material("standard").unwrap();
    let opts = SliceOptions { layer_height_mm: Some(0.2), aa: 1 };
    let s = slice_mesh(&mesh, &printer, material, &opts, |_| Ok(())).unwrap();
    (s.lit_area_mm2, mesh)
}

#[test]
fn the_slicer_stands_the_fitting_on_the_plate() {
    let img = photo(120, 60);
    let surface = shapes::cylinder(45.0, 30.0, 96, 4);
    let spec = FittingSpec::new(Socket::E27);
    let lit = litho::generate(&surface, &img, &params(Some(spec))).unwrap();
    let (areas, mesh) = lit_areas(&lit, lit.report.plate_rim);
    // The flat face on the plate: faces at the lowest y facing down.
    let (lo, _) = mesh.bounds().unwrap();
    let on_plate: f64 = (0..mesh.face_count())
        .filter(|&f| mesh.corners(f).iter().all(|p| (p[1] - lo[1]).abs() < 1e-6))
        .map(|f| mesh.face_area(f))
        .sum();
    let (bore, rim) = (spec.bore_mm / 2.0, 45.0);
    // The spider covers far more than the rim ring: ring, spokes and the shade's wall.
    assert!(on_plate > 0.2 * std::f64::consts::PI * (rim * rim - bore * bore), "{on_plate} mm² on the plate");
    assert!(
        (areas[0] - on_plate).abs() < 0.03 * on_plate,
        "layer 0 exposes {:.0} mm², the spider's face is {on_plate:.0} mm²",
        areas[0]
    );
    let mid = areas[areas.len() / 2];
    assert!(areas[0] > 2.0 * mid, "layer 0 {:.0} mm² vs the wall's {mid:.0} mm²", areas[0]);
    // Stood the other way, the spider would be the last layers.
    let (other, _) = lit_areas(&lit, Rim::Bottom);
    assert!(other[0] < 0.5 * areas[0] && *other.last().unwrap() > 0.9 * areas[0]);
}

/// Mapped thickness per inner vertex with the flat coordinates, for `controls`.
fn mapped(controls: ImageControls) -> (Vec<f64>, Vec<[f64; 2]>, [f64; 2]) {
    let surface = shapes::cylinder(40.0, 60.0, 96, 8);
    let p = Params { image: controls, check_self_intersections: false, ..params(None) };
    let lit = litho::generate(&surface, &photo(160, 80), &p).unwrap();
    (lit.thickness, lit.flat, lit.flat_size)
}

#[test]
fn tone_fit_and_border_change_the_thickness_as_they_say() {
    let p = Params::default();
    let (t0, flat, size) = mapped(ImageControls::default());
    let span = p.tmax - p.tmin;
    // Brightness back from the plain map (linear curve: Eq. 3.8 inverted).
    let s0: Vec<f64> = t0.iter().map(|t| 1.0 - (t - p.tmin) / span).collect();
    let close = |a: &[f64], want: &dyn Fn(usize) -> f64, what: &str| {
        let worst = (0..a.len()).map(|i| (a[i] - want(i)).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-9, "{what}: off by up to {worst} mm");
    };
    let (neg, ..) = mapped(ImageControls { negative: true, ..Default::default() });
    close(&neg, &|i| p.tmin + span * s0[i], "negative");
    let (gam, ..) = mapped(ImageControls { gamma: 2.2, ..Default::default() });
    close(&gam, &|i| p.tmin + span * (1.0 - s0[i].powf(2.2)), "gamma");
    let (con, ..) = mapped(ImageControls { contrast: 1.8, ..Default::default() });
    close(&con, &|i| p.tmin + span * (1.0 - (0.5 + 1.8 * (s0[i] - 0.5)).clamp(0.0, 1.0)), "contrast");
    assert!(gam.iter().sum::<f64>() > t0.iter().sum::<f64>(), "gamma above 1 did not darken");

    // A 6 mm border at tmin along both rims, the rest untouched.
    let (bor, ..) = mapped(ImageControls { border_mm: 6.0, plain: Plain::Thin, ..Default::default() });
    let in_border = |i: usize| flat[i][1].abs() > size[1] / 2.0 - 6.0;
    let k = (0..bor.len()).filter(|&i| in_border(i)).count() as f64 / bor.len() as f64;
    assert!((k - 12.0 / size[1]).abs() < 0.05, "border holds {k:.3} of the wall");
    close(&bor, &|i| if in_border(i) { p.tmin } else { t0[i] }, "border");

    // Contain: a 2:1 photo on a 251 × 60 mm wall shows whole, 120 mm wide, plain (thick) beside it.
    let (con, cflat, _) = mapped(ImageControls { fit: Fit::Contain, ..Default::default() });
    let shown = size[1] * 2.0;
    for i in 0..con.len() {
        if cflat[i][0].abs() > shown / 2.0 + 1e-6 {
            assert_eq!(con[i], p.tmax, "margin at x = {:.1}", cflat[i][0]);
        }
    }
    let (lo, hi) = (0..con.len())
        .filter(|&i| cflat[i][0].abs() < shown / 2.0 - 1.0)
        .fold((f64::INFINITY, 0.0f64), |(a, b), i| (a.min(con[i]), b.max(con[i])));
    // The whole ramp shows: both ends of the photo's range are inside the shown part.
    assert!(lo < p.tmin + 0.1 * span && hi > p.tmax - 0.1 * span, "shown range {lo:.2}..{hi:.2}");
}

#[test]
fn a_brim_is_a_flat_foot_ring_on_the_other_rim() {
    use lampshade::litho::fitting::BrimSpec;
    let img = photo(120, 60);
    let surface = shapes::cone(50.0, 40.0, 40.0, 96, 6);
    for fitting in [None, Some(FittingSpec::new(Socket::E27))] {
        let rim = fitting.map_or(Rim::Bottom, |f: FittingSpec| f.rim.opposite());
        let brim = BrimSpec { width_mm: 8.0, thickness_mm: 2.0, rim };
        let p = Params { brim: Some(brim), ..params(fitting) };
        let lit = litho::generate(&surface, &img, &p).unwrap();
        let m = &lit.mesh;
        let edges = topology::edge_report(m);
        assert!(edges.is_closed_manifold(), "{fitting:?}: brim leaves the solid open");
        let spokes = fitting.map_or(0, |f| f.spokes as i64);
        assert_eq!(topology::euler_characteristic(m), -2 * spokes);
        assert!(intersect::self_intersections(m, 10).is_empty());
        assert_eq!(lit.report.plate_rim, fitting.map_or(Rim::Bottom, |f| f.rim));
        // The foot: a flat ring at the solid's lowest y, reaching 8 mm beyond the outer wall.
        let (lo, _) = m.bounds().unwrap();
        let foot: Vec<usize> = (0..m.face_count())
            .filter(|&f| m.corners(f).iter().all(|p| (p[1] - lo[1]).abs() < 1e-9))
            .collect();
        let reach = foot
            .iter()
            .flat_map(|&f| m.corners(f))
            .map(|p| (p[0] * p[0] + p[2] * p[2]).sqrt())
            .fold(0.0, f64::max);
        // The bottom rim is the grid's row 0; vertex v + n is the outer wall's beside inner vertex v.
        let outer_bottom = (0..lit.report.grid.cols)
            .map(|v| m.positions[v + lit.report.vertices_wall])
            .map(|p| (p[0] * p[0] + p[2] * p[2]).sqrt())
            .fold(0.0, f64::max);
        assert!(
            (reach - outer_bottom - 8.0).abs() < 0.05,
            "foot reaches {reach:.2}, outer wall {outer_bottom:.2}"
        );
        let area: f64 = foot.iter().map(|&f| m.face_area(f)).sum();
        // Between the rings the thinnest and the thickest wall would give.
        let ring = |t: f64| std::f64::consts::PI * ((50.0 + t + 8.0f64).powi(2) - 50.0 * 50.0);
        let (lo_a, hi_a) = (ring(p.tmin) * 0.99, ring(p.tmax));
        assert!(area > lo_a && area < hi_a, "foot {area:.0} mm², not within {lo_a:.0}..{hi_a:.0}");
    }
    // Both on one rim is refused.
    let both = Params {
        brim: Some(BrimSpec { width_mm: 5.0, thickness_mm: 2.0, rim: Rim::Top }),
        ..params(Some(FittingSpec::new(Socket::E27)))
    };
    assert!(litho::generate(&surface, &img, &both).is_err());
}

#[test]
fn the_shapes_people_buy_take_a_photo_and_a_fitting() {
    let img = photo(120, 60);
    let drum = shapes::drum(60.0, 50.0, 18.0, 128, 10);
    let bell = shapes::bell(60.0, 70.0, 128, 14);
    let hexagon = shapes::prism(55.0, 60.0, 6, 120, 8);
    let pentagon = shapes::prism(55.0, 60.0, 5, 120, 8);
    // Each is an open band with two rims; the drum's top rim is its ring's inner edge, flat.
    for (name, m) in [("drum", &drum), ("bell", &bell), ("hexagon", &hexagon), ("pentagon", &pentagon)] {
        assert!(topology::check_lampshade(m).is_ok(), "{name} is not an open band");
        let lit = litho::generate(m, &img, &params(None)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(topology::edge_report(&lit.mesh).is_closed_manifold(), "{name}");
        assert_eq!(lit.report.euler_characteristic, 0, "{name}");
        assert_eq!(lit.report.self_intersections, Some(0), "{name}");
    }
    let top_ring: Vec<f64> = drum
        .positions
        .iter()
        .filter(|p| (p[1] - 50.0).abs() < 1e-9)
        .map(|p| (p[0] * p[0] + p[2] * p[2]).sqrt())
        .collect();
    let (lo, hi) = top_ring.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &r| (a.min(r), b.max(r)));
    assert!(lo < 42.1 && hi > 59.9, "drum ring spans {lo:.1}..{hi:.1} mm");
    // Panels are flat: every hexagon vertex lies on one of six planes at the apothem.
    let apothem = 55.0 * (std::f64::consts::PI / 6.0).cos();
    for p in &hexagon.positions {
        let a = p[0].atan2(p[2]);
        let k = (a / (std::f64::consts::TAU / 6.0) - 0.5).round() + 0.5;
        let mid = k * std::f64::consts::TAU / 6.0;
        let d = p[0] * mid.sin() + p[2] * mid.cos();
        assert!((d - apothem).abs() < 1e-9, "vertex {p:?} is {d} from the axis along its panel's normal");
    }
    for (name, m, socket) in
        [("drum", &drum, Socket::E27), ("bell", &bell, Socket::Gu10), ("hexagon", &hexagon, Socket::E14)]
    {
        let spec = FittingSpec::new(socket);
        let lit = litho::generate(m, &img, &params(Some(spec))).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_fitted(&lit, &spec);
    }
}
