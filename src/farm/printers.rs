//! What the farm asks of a printer: the one driver interface of [`crate::printer::driver`], made for
//! each configured printer by a [`DriverFactory`]. The scheduler only knows [`PrinterDriver`].

use super::config::PrinterConfig;
pub(crate) use crate::printer::driver::Backoff;
pub use crate::printer::driver::{
    control_channel, CancellationToken, Control, ControlReceiver, DriverError, DriverEvent, DriverKind,
    DriverSpec, ErrorKind, EventSender, JobFile, Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
use crate::slice::profile::Profiles;
use std::sync::Arc;

/// Makes the driver for a configured printer.
pub type DriverFactory =
    Arc<dyn Fn(&PrinterConfig) -> Result<Box<dyn PrinterDriver>, DriverError> + Send + Sync>;

/// What the back end of `p` needs, from its `[[printer]]` entry and its profile in `profiles`.
pub(crate) fn driver_spec(p: &PrinterConfig, profiles: &Profiles) -> DriverSpec {
    let mut s = DriverSpec::new(&p.name, p.driver, p.port.clone().unwrap_or_default());
    s.address = p.address.clone();
    s.api_key_file = p.api_key_file.clone();
    s.password_file = p.password_file.clone();
    s.user = p.user.clone();
    s.mainboard_id = p.mainboard_id.clone();
    // `[sdcp]` was checked when the config was read.
    if let Ok(o) = p.sdcp.options(p.protocol) {
        s.sdcp = o;
    }
    if let Some(port) = p.discovery_port {
        s.discovery.set_port(port);
    }
    if let Some(ip) = p.discovery_address {
        s.discovery.set_ip(ip);
    }
    s.baud = p.baud;
    s.storage = p.storage.clone();
    s.storage_reattach = p.storage_reattach.clone();
    s.framebuffer = p.framebuffer.clone();
    s.fb_geometry = p.fb_geometry.clone();
    if let Some(on) = &p.light_on {
        s.light_on = on.clone();
    }
    if let Some(off) = &p.light_off {
        s.light_off = off.clone();
    }
    s.time_scale = p.time_scale;
    s.expected_model = Some(p.profile.clone());
    // ChiTu and G-code boards cannot tell their display: the profile's is what a job must match
    // (an SDCP printer tells its own, and the driver checks that).
    if let Ok(profile) = profiles.printer(&p.slice_profile()) {
        s.expected_resolution = Some((profile.resolution_px[0], profile.resolution_px[1]));
        s.expected_format = Some(profile.format);
    }
    s
}

/// Drivers for real (or mock) printers, each back end as its `[[printer]]` entry names, each
/// expecting the display of its profile in `profiles` (the pipeline's: built-in, `[profiles]`
/// and the printer's own overrides).
pub fn real_drivers(profiles: Profiles) -> DriverFactory {
    Arc::new(move |p: &PrinterConfig| crate::printer::open_driver(driver_spec(p, &profiles)))
}
