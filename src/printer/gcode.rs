//! Stream a plain G-code file over the Marlin host protocol (`lampshade send`), through the one
//! line client in [`crate::printer::marlin`] (numbered lines, checksums, resends, lost `ok`s).

pub use crate::printer::marlin::MarlinError as SendError;
use crate::printer::marlin::{MarlinClient, MarlinOptions};
use std::time::Duration;
use tokio::time::Instant;

/// How `send` behaves.
pub type SendOptions = MarlinOptions;

/// What a finished send did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SendReport {
    /// Command lines delivered.
    pub lines: u32,
    /// Lines sent again on the printer's request.
    pub resends: u32,
    /// Lost `ok`s recovered by timeout.
    pub timeouts: u32,
    /// `busy:` keep-alives seen.
    pub busy: u32,
    /// `Error:` messages the printer sent about commands (not about transport).
    pub command_errors: Vec<String>,
    /// Wall time.
    pub elapsed: Duration,
}

/// The commands of a G-code text: comments and blank lines dropped, whitespace trimmed.
pub fn gcode_commands(text: &str) -> Vec<String> {
    text.lines()
        .map(|l| l.split(';').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(|l| {
            // A file that already carries line numbers or checksums gets fresh ones from us.
            let l = l.split('*').next().unwrap_or(l).trim();
            match l.strip_prefix('N') {
                Some(rest) if rest.starts_with(|c: char| c.is_ascii_digit()) => {
                    rest.trim_start_matches(|c: char| c.is_ascii_digit()).trim().to_string()
                }
                _ => l.to_string(),
            }
        })
        .filter(|l| !l.is_empty())
        .collect()
}

/// Send `commands` to the printer at `port`; `progress(done, total)` is called after each line.
pub async fn send_gcode(
    port: &str,
    baud: u32,
    commands: &[String],
    opts: &SendOptions,
    mut progress: impl FnMut(u32, u32),
) -> Result<SendReport, SendError> {
    let t0 = Instant::now();
    let mut client = MarlinClient::connect(port, baud, opts.clone()).await?;
    let total = commands.len() as u32;
    let mut report = SendReport::default();
    for (i, cmd) in commands.iter().enumerate() {
        let reply = match client.command(cmd).await {
            Ok(r) => r,
            Err(e) => {
                client.close().await;
                return Err(e);
            }
        };
        let n = client.last_line();
        report.command_errors.extend(reply.errors.into_iter().map(|e| format!("line {n}: {e}")));
        report.lines += 1;
        progress(i as u32 + 1, total);
    }
    let st = client.stats();
    report.resends = st.resends;
    report.timeouts = st.timeouts;
    report.busy = st.busy;
    client.close().await;
    report.elapsed = t0.elapsed();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_lose_comments_numbers_and_checksums() {
        let c = gcode_commands("; header\nG28 ; home\n\nN5 G1 Z5*44\nM106 S255\n   \n");
        assert_eq!(c, vec!["G28", "G1 Z5", "M106 S255"]);
    }
}
