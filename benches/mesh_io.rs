//! Reading, welding and refining at real sizes; prints seconds and rates (no assertions).
//!
//! `CARGO_TARGET_DIR=/work/bench-target cargo bench --bench mesh_io`

use lampshade::mesh::{io, refine, shapes};
use std::time::Instant;

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    // ~1M triangles: 1000 columns × 500 rows × 2.
    let m = shapes::vase(80.0, 200.0, 1000, 500);
    println!("surface: {} vertices, {} triangles", m.vertex_count(), m.face_count());

    let bin = dir.path().join("vase.stl");
    let t = Instant::now();
    io::write_stl(&bin, &m).expect("write");
    let size = std::fs::metadata(&bin).map(|m| m.len()).unwrap_or(0);
    println!("write binary STL: {:.3} s ({:.0} MB)", t.elapsed().as_secs_f64(), size as f64 / 1e6);

    let t = Instant::now();
    let r = io::read_mesh(&bin).expect("read");
    let s = t.elapsed().as_secs_f64();
    println!(
        "read + weld binary STL: {s:.3} s, {:.2} M triangles/s, {} vertices",
        r.face_count() as f64 / s / 1e6,
        r.vertex_count()
    );

    // Where the time goes: stl_io's triangle iterator alone, then welding a triangle soup alone.
    let t = Instant::now();
    let mut f = std::io::BufReader::new(std::fs::File::open(&bin).expect("open"));
    let n = stl_io::create_stl_reader(&mut f).expect("stl").count();
    println!("  of which stl_io iteration: {:.3} s ({n} triangles)", t.elapsed().as_secs_f64());
    let soup: Vec<[f64; 3]> = m.triangles.iter().flat_map(|t| t.map(|v| m.positions[v as usize])).collect();
    let tris: Vec<[u32; 3]> = (0..m.face_count() as u32).map(|i| [3 * i, 3 * i + 1, 3 * i + 2]).collect();
    let t = Instant::now();
    let w = io::weld(&soup, &tris, None);
    println!("  of which welding: {:.3} s ({} vertices)", t.elapsed().as_secs_f64(), w.vertex_count());

    let obj = dir.path().join("vase.obj");
    {
        use std::io::Write;
        let mut w = std::io::BufWriter::new(std::fs::File::create(&obj).expect("obj"));
        for p in &m.positions {
            writeln!(w, "v {} {} {}", p[0], p[1], p[2]).expect("obj");
        }
        for f in &m.triangles {
            writeln!(w, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1).expect("obj");
        }
    }
    let t = Instant::now();
    let r = io::read_mesh(&obj).expect("read obj");
    println!("read OBJ: {:.3} s ({} triangles)", t.elapsed().as_secs_f64(), r.face_count());

    // A 200-triangle CAD cylinder of slivers refined to 0.3 mm: the generate default for a
    // 500 × 800 photo on a 300 × 150 mm shade is about this spacing.
    let cad = shapes::cylinder(47.7, 150.0, 100, 1);
    for spacing in [0.6, 0.3] {
        let t = Instant::now();
        let r = refine::refine_to_spacing(&cad, spacing, 20_000_000).expect("refine");
        let s = t.elapsed().as_secs_f64();
        println!(
            "refine 200 slivers to {spacing} mm: {s:.3} s, {} vertices, {} triangles ({:.2} M triangles/s)",
            r.vertex_count(),
            r.face_count(),
            r.face_count() as f64 / s / 1e6
        );
    }
}
