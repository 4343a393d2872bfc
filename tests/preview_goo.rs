//! The `.goo` preview images as written into a real file decode: sizes, and a lit lampshade on a
//! dark background.

use lampshade::preview::render::BACKGROUND;
use lampshade::preview::{file_previews, Optics};
use lampshade::slice::format::{self, Format};

mod common;
use common::cylinder_shell::cylinder_shell;

/// Big-endian RGB565 → 8-bit RGB, written from the spec (red 5 bits, green 6, blue 5).
fn decode_rgb565(bytes: &[u8], side: usize) -> Vec<[u8; 3]> {
    assert_eq!(bytes.len(), 2 * side * side);
    bytes
        .chunks_exact(2)
        .map(|b| {
            let v = u16::from_be_bytes([b[0], b[1]]);
            let (r, g, bl) = ((v >> 11) & 0x1f, (v >> 5) & 0x3f, v & 0x1f);
            [(r << 3 | r >> 2) as u8, (g << 2 | g >> 4) as u8, (bl << 3 | bl >> 2) as u8]
        })
        .collect()
}

#[test]
fn goo_previews_decode_to_a_lit_shade_on_the_dark_room() {
    let optics = Optics::default();
    // Thin (bright) on the left half of the front, thick (dark) on the right half.
    let sh = cylinder_shell(30.0, 60.0, 160, 40, &|q| if q[0] < 0.0 { optics.tmin } else { optics.tmax });
    let profiles = lampshade::slice::profile::Profiles::builtin();
    let printer = profiles.printer("saturn3-ultra").unwrap();
    let material = profiles.material("standard").unwrap();
    let header = lampshade::slice::job_header(printer, "standard", material, 0.05, 16, None);
    let images = file_previews(&sh.mesh, &optics, Format::Goo.preview_sizes());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("previews.goo");
    format::create(&path, &header).unwrap().finish(&header, &images).unwrap();
    // Spec V1.2: the small preview at byte 194 (after the version, magic, software, time, printer
    // and profile strings and three u16s), its 0d 0a, then the big one.
    let bytes = std::fs::read(&path).unwrap();
    let small_at = 4 + 8 + 32 + 24 + 24 + 32 + 32 + 32 + 2 + 2 + 2;
    let big_at = small_at + 2 * 116 * 116 + 2;
    assert_eq!(&bytes[big_at - 2..big_at], b"\r\n");
    for (at, side) in [(small_at, 116usize), (big_at, 290usize)] {
        let px = decode_rgb565(&bytes[at..at + 2 * side * side], side);
        let at = |x: usize, y: usize| px[y * side + x];
        // Corners: the room, within RGB565 rounding.
        let c = at(0, 0);
        for k in 0..3 {
            assert!((c[k] as i32 - BACKGROUND[k] as i32).abs() <= 8, "corner {c:?}");
        }
        // Left of centre glows brighter than right of centre (seen from the front, flat x grows to the right).
        let luma = |p: [u8; 3]| p[0] as u32 + p[1] as u32 + p[2] as u32;
        let (l, r) = (at(side * 2 / 5, side / 2), at(side * 3 / 5, side / 2));
        assert!(luma(l) > luma(r) + 100, "left {l:?} right {r:?}");
        // Warm light: red over blue.
        assert!(l[0] > l[2]);
    }
}
