//! Faults a mock lampshade printer injects on request (`--faults name=value,…`).

use crate::printer::faults::{fault_list, FaultListError};

/// Faults to inject. Every layer-triggered fault fires once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Probability that a received bit is flipped.
    pub bit_error: f64,
    /// Probability that a frame `ack` (in G-code mode: an `ok`) is not sent.
    pub drop_ack: f64,
    /// Close the pty after this layer finished and make a new one (host sees a hang-up).
    pub disconnect_at: Option<u32>,
    /// Reboot (forget everything, announce `start`) after this layer finished.
    pub reboot_at: Option<u32>,
    /// Raise a printer fault (`Error:fault resin low`) after this layer finished.
    pub error_at: Option<u32>,
    /// Clear that fault by itself after this many real seconds, as an operator pressing resume on
    /// the printer's own screen would (without it only the host's `M6006` clears it).
    pub error_clear_s: Option<f64>,
    /// Stall (read nothing, say nothing, execute nothing) after this layer finished.
    pub stall_at: Option<u32>,
    /// How long a stall lasts, real seconds (not scaled: the host's timeouts are real).
    pub stall_s: f64,
    /// Probability of `busy:` keep-alives (with a short delay) before a command's `ok`.
    pub busy: f64,
    /// Probability that a good command line is answered with a resend request instead.
    pub resend: f64,
    /// The first line after start is answered this many real seconds late, as a board that resets
    /// when its port opens (an Arduino-style auto-reset takes 1–2 s before it reads the line).
    pub slow_first_s: f64,
}

impl Faults {
    /// Parse `bit-error=1e-5,drop-ack=0.01,disconnect-at=120,reboot-at=300,busy=0.02,...`
    /// (`stall-at=K` stalls 5 s unless `stall-s=S` says otherwise).
    pub fn parse(s: &str) -> Result<Faults, FaultListError> {
        let mut f = Faults { stall_s: 5.0, ..Faults::default() };
        for item in fault_list(s) {
            let item = item?;
            match item.name {
                "bit-error" => f.bit_error = item.probability()?,
                "drop-ack" => f.drop_ack = item.probability()?,
                "busy" => f.busy = item.probability()?,
                "resend" => f.resend = item.probability()?,
                "disconnect-at" => f.disconnect_at = Some(item.layer()?),
                "reboot-at" => f.reboot_at = Some(item.layer()?),
                "error-at" => f.error_at = Some(item.layer()?),
                "stall-at" => f.stall_at = Some(item.layer()?),
                "error-clear-s" => f.error_clear_s = Some(item.seconds(3600.0)?),
                "slow-first-s" => f.slow_first_s = item.seconds(60.0)?,
                "stall-s" => f.stall_s = item.seconds(3600.0)?,
                _ => {
                    return Err(item.unknown(
                        "known: bit-error, drop-ack, busy, resend, disconnect-at, reboot-at, error-at, \
                         error-clear-s, stall-at, stall-s, slow-first-s",
                    ))
                }
            }
        }
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_and_reject_nonsense() {
        let f =
            Faults::parse("bit-error=1e-5,drop-ack=0.01,disconnect-at=120,reboot-at=300,busy=0.02").unwrap();
        assert_eq!(f.bit_error, 1e-5);
        assert_eq!(f.disconnect_at, Some(120));
        assert_eq!(f.reboot_at, Some(300));
        assert!(Faults::parse("drop-ack=2").is_err());
        assert!(Faults::parse("gremlins=1").is_err());
        assert!(Faults::parse("reboot-at=x").is_err());
    }
}
