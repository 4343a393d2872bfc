//! Shared by the SDCP tests: the tiny display's profile, a job of noisy layers for it, free ports.

use lampshade::slice::format::goo::{GooHeader, GooWriter, LayerDef, RleEncoder};
use std::path::{Path, PathBuf};

/// Layers in [`noisy_job`].
pub const LAYERS: u32 = 24;
/// The display of the test profile (and of the job): 256 × 128 px.
pub const RES: (u32, u32) = (256, 128);
/// The mocks' clock and the host's heartbeat run at this scale: a layer (5 printer s) is 100 ms.
pub const SCALE: &str = "0.02";
/// A profile with the job's display, for the mock (`--config`) and the daemon.
pub const PROFILE: &str = "[profiles.tiny-sdcp]\nbase = \"saturn3-ultra\"\nname = \"Tiny SDCP\"\n\
                           resolution_px = [256, 128]\ndisplay_mm = [25.6, 12.8]\n";

/// A job of `LAYERS` noisy layers (so the file is over 1 MB and the layers' CRCs differ).
pub fn noisy_job(path: &Path) -> PathBuf {
    let header = GooHeader {
        printer_name: "Tiny SDCP".into(),
        x_resolution: RES.0 as u16,
        y_resolution: RES.1 as u16,
        ..GooHeader::default()
    };
    let mut w = GooWriter::create(path, header.clone()).unwrap();
    let mut rng = fastrand::Rng::with_seed(13);
    for k in 0..LAYERS {
        let mut e = RleEncoder::new();
        for _ in 0..RES.0 * RES.1 {
            e.run(rng.u8(1..255), 1);
        }
        let def = LayerDef {
            z_mm: 0.05 * (k + 1) as f32,
            exposure_s: 3.0,
            lift_mm: 2.0,
            lift_speed: 120.0,
            retract_mm: 2.0,
            retract_speed: 120.0,
            ..LayerDef::default()
        };
        w.write_layer(&def, &e.finish()).unwrap();
    }
    w.finish(header).unwrap();
    path.to_path_buf()
}

/// A TCP port free on loopback now.
pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A UDP port free on loopback now.
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A mainboard id no other test uses (so tests sharing a broker never hear each other).
pub fn unique_mainboard() -> String {
    format!("{:016x}", fastrand::u64(..))
}
