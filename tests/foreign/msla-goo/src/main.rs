//! `msla-goo-check FILE`: decode a `.goo` with msla_format and print its header and, per layer,
//! its settings, the pixels its runs cover and their grey sum, one line each.

use msla_format::goo::{File, LayerDecoder};
use msla_format::serde::SliceDeserializer;

fn main() {
    let path = std::env::args().nth(1).expect("usage: msla-goo-check FILE");
    let bytes = std::fs::read(&path).expect("read the file");
    let file = match File::deserialize(&mut SliceDeserializer::new(&bytes)) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("{path}: msla_format cannot read it: {e}");
            std::process::exit(1);
        }
    };
    let h = &file.header;
    println!(
        "header {} {} {} {} {} {} {} {} {}",
        h.x_resolution,
        h.y_resolution,
        h.layer_count,
        h.layer_thickness.raw(),
        h.exposure_time.raw(),
        h.bottom_exposure_time.raw(),
        h.bottom_layers,
        h.anti_aliasing_level,
        h.printer_name
    );
    for (i, l) in file.layers.iter().enumerate() {
        let (mut pixels, mut grey) = (0u64, 0u64);
        for run in LayerDecoder::new(&l.data) {
            pixels += run.length;
            grey += run.length * run.value as u64;
        }
        let sum_ok = msla_format_checksum(&l.data) == l.checksum;
        println!(
            "layer {i} {} {} {} {pixels} {grey} {sum_ok}",
            l.layer_position_z.raw(),
            l.layer_exposure_time.raw(),
            l.light_pwm
        );
    }
}

/// The spec's layer checksum (the NOT of the chunks' byte sum), as the decoder's layer type checks it.
fn msla_format_checksum(data: &[u8]) -> u8 {
    !data.iter().fold(0u8, |s, &b| s.wrapping_add(b))
}
