//! `lampshade discover`: find SDCP printers on the network, V1 and V3 together, and say what
//! they are.

use lampshade::printer::sdcp::discovery::{discover, Found};
use lampshade::printer::sdcp::link::Link;
use lampshade::printer::sdcp::protocol::{CONTROL_PORT, DISCOVERY_PORT, WEBSOCKET_PATH};
use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

/// Arguments of `lampshade discover`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Seconds to wait for answers.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
    /// UDP port the probe goes to.
    #[arg(long, default_value_t = DISCOVERY_PORT)]
    pub port: u16,
    /// Where the probe goes: the local segment's broadcast, or a printer's address (repeat for more).
    #[arg(long, default_value = "255.255.255.255")]
    pub to: Vec<IpAddr>,
    /// Port of the printers' WebSocket, asked for each one's display resolution.
    #[arg(long, default_value_t = CONTROL_PORT)]
    pub control_port: u16,
}

/// Run `lampshade discover`: one line per printer that answered.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !(args.timeout > 0.0 && args.timeout <= 600.0) {
        anyhow::bail!("--timeout {}: must lie in (0, 600] seconds", args.timeout);
    }
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let mut found: Vec<Found> = Vec::new();
        for ip in &args.to {
            let to = SocketAddr::new(*ip, args.port);
            for f in discover(to, Duration::from_secs_f64(args.timeout), None).await? {
                if !found.iter().any(|g| g.data.mainboard_id == f.data.mainboard_id) {
                    found.push(f);
                }
            }
        }
        if found.is_empty() {
            let to: Vec<String> =
                args.to.iter().map(|ip| SocketAddr::new(*ip, args.port).to_string()).collect();
            eprintln!("no SDCP printer answered M99999 at {} within {} s", to.join(", "), args.timeout);
            return Ok(());
        }
        println!(
            "{:<20} {:<22} {:<18} {:<8} {:<10} {:<12} address",
            "name", "model", "mainboard id", "sdcp", "firmware", "resolution"
        );
        for f in &found {
            // A V1 printer tells its display in the answer; a V3 one on its WebSocket.
            let (res, at) = match &f.attributes {
                Some(a) if f.is_v1() => (a.resolution.clone(), f.from.to_string()),
                _ => (resolution(f, args.control_port).await, f.ip().to_string()),
            };
            println!(
                "{:<20} {:<22} {:<18} {:<8} {:<10} {:<12} {}",
                f.data.name,
                f.data.machine_name,
                f.data.mainboard_id,
                f.data.protocol_version,
                f.data.firmware_version,
                res,
                at
            );
        }
        Ok(())
    })
}

/// The display the printer reports in its attributes (the discovery answer has none).
async fn resolution(f: &Found, port: u16) -> String {
    let url = format!("ws://{}{WEBSOCKET_PATH}", SocketAddr::new(f.ip(), port));
    let Ok(mut link) = Link::connect(&url, &f.data.mainboard_id, Duration::from_secs(2)).await else {
        return "?".into();
    };
    let r = link.attributes(Duration::from_secs(2)).await;
    link.close().await;
    r.map_or_else(|_| "?".into(), |a| a.resolution)
}
