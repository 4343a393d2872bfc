//! How a print on a file printer ended, judged from what the printer can tell.
//!
//! A file printer (`chitu-serial`, `sdcp`) prints the job on its own clock; once it no longer
//! prints it, the host must tell a finished print from an interrupted one, while it follows the
//! print and after a restart alike. Some firmware says so itself (SDCP's `Complete`); for the rest
//! the end is judged from what the printer can tell: the selected file, where Z stands, whether its
//! byte counter reached the last layer, and whether the layers left took their time. One judgement
//! for every file printer, so their follow loops and their proofs after a restart agree; what it
//! decides is said in words for the job's record.

/// A printer may run its layers this much faster than the job's layer times say (moves the file
/// gives at nominal speed) and still count as having had the time to print them.
const TIME_MARGIN: f64 = 0.9;

/// What the printer says itself about how the job's file ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Word {
    /// It says it completed the job's file.
    Complete,
    /// It says the print was stopped (at its panel or by an error); its words, if any, follow
    /// the sentence (": …").
    Stopped(String),
    /// Its firmware cannot say: it is only idle.
    Silent,
}

/// The job as the judgement needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan<'a> {
    /// Layers in the job.
    pub layers: u32,
    /// Printer seconds each layer takes, when the host knows them (empty: it does not).
    pub seconds: &'a [f64],
    /// Z of the last layer and of the layer below it (mm), when the file gives them.
    pub top_z: Option<(f32, f32)>,
}

/// A moment since which the print cannot have ended sooner than its remaining layers take.
#[derive(Clone, Debug, PartialEq)]
pub struct Since {
    /// At that moment layer `unstarted` and every later one had not started.
    pub unstarted: u32,
    /// Printer seconds since that moment.
    pub ago_s: f64,
    /// The moment in words ("the last status showing layer 7", "the job was copied to the drive").
    pub what: String,
}

/// What a printer that no longer prints the job shows about it.
#[derive(Clone, Debug, PartialEq)]
pub struct Seen {
    /// The job's file as the printer names it.
    pub file: String,
    /// The printer's own word on the end.
    pub word: Word,
    /// The job's file is still the selected one (`None`: the printer does not say).
    pub selected: Option<bool>,
    /// Where Z stands now (`None`: the printer does not say).
    pub z_mm: Option<f32>,
    /// Layers the host knows finished.
    pub done: u32,
    /// The printer was seen on the last layer (its byte counter reached that layer's data).
    pub last_layer_read: bool,
    /// Since when the remaining layers' time is measured, when known.
    pub since: Option<Since>,
}

/// The judgement.
#[derive(Clone, Debug, PartialEq)]
pub enum End {
    /// The print finished; how that was judged, for the job's record.
    Finished {
        /// The evidence, in words.
        how: String,
    },
    /// The print did not finish; why, for the job's record.
    Interrupted {
        /// The evidence, in words.
        reason: String,
    },
}

/// Judge how the print of `plan` ended from what the printer showed (`seen`). Finished when the
/// printer says it completed the file, or when it is idle, tells its selected file or Z, nothing
/// it tells speaks against a finish (another file or none selected, Z below the last layer) and
/// something shows the last layer reached: Z at its height or above, the byte counter in its data,
/// or else the layers left having had their time (too little time with nothing else showing the
/// last layer reached is an interruption). Interrupted otherwise: never finished on no evidence.
pub fn judge(plan: &Plan<'_>, seen: &Seen) -> End {
    let after = format!("after layer {} of {}", seen.done.min(plan.layers), plan.layers);
    let file = &seen.file;
    let interrupted =
        |why: String| End::Interrupted { reason: format!("the printer went idle {after} {why}") };
    match &seen.word {
        Word::Complete => return End::Finished { how: format!("the printer reported {file} complete") },
        Word::Stopped(words) => {
            return End::Interrupted {
                reason: format!("the print was stopped at the printer {after}{words}"),
            }
        }
        Word::Silent => {}
    }
    let mut how = vec!["idle".to_string()];
    match seen.selected {
        Some(false) => {
            return interrupted(format!(
                "and no longer has {file} selected (stopped at the printer, or rebooted)"
            ))
        }
        Some(true) => how[0] = format!("idle with {file} selected"),
        None => {}
    }
    if seen.selected.is_none() && seen.z_mm.is_none() {
        return interrupted(
            "and tells neither its selected file nor its position: its end cannot be judged".into(),
        );
    }
    // Where the plate stands is the firmest evidence: the plate went to the last layer's height.
    let mut reached = false;
    if let (Some(z), Some((top, below))) = (seen.z_mm, plan.top_z) {
        // Closer to the last layer's height than to the one below it, or above (lifted at the end).
        if z < (top + below) / 2.0 {
            return interrupted(format!(
                "with Z at {z:.3} mm, below the last layer's {top:.3} mm: it did not reach the last layer"
            ));
        }
        reached = true;
        how.push(if z <= top + (top - below).abs() / 2.0 {
            format!("Z at the last layer's height ({z:.3} mm)")
        } else {
            format!("Z at {z:.3} mm, above the last layer's {top:.3} mm")
        });
    }
    if seen.last_layer_read {
        reached = true;
        how.push("its byte counter reached the last layer".into());
    }
    let mut timed = false;
    if let (Some(s), false) = (&seen.since, plan.seconds.is_empty()) {
        let from = (s.unstarted as usize).min(plan.seconds.len());
        let need: f64 = plan.seconds[from..].iter().sum();
        if s.ago_s >= need * TIME_MARGIN && from < plan.seconds.len() {
            timed = true;
            let layers = match plan.layers.saturating_sub(1) {
                last if last as usize > from => format!("layers {from} to {last}"),
                _ => format!("layer {from}"),
            };
            how.push(format!(
                "the remaining layers' time elapsed ({need:.1} s for {layers} within {:.1} s since {})",
                s.ago_s, s.what
            ));
        } else if s.ago_s < need * TIME_MARGIN && !reached {
            // Only a printer faster than its file, or one that stopped, ends sooner.
            return interrupted(format!(
                "only {:.1} s after {}: the layers left take {need:.1} s",
                s.ago_s, s.what
            ));
        }
    }
    if !reached && !timed {
        return interrupted("and nothing it tells shows the last layer printed".into());
    }
    End::Finished { how: join(&how) }
}

/// `a`, `a and b`, `a, b and c`.
fn join(parts: &[String]) -> String {
    match parts {
        [] => String::new(),
        [a] => a.clone(),
        [init @ .., last] => format!("{} and {last}", init.join(", ")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECONDS: [f64; 4] = [5.0, 5.0, 5.0, 5.0];

    fn plan() -> Plan<'static> {
        Plan { layers: 4, seconds: &SECONDS, top_z: Some((0.2, 0.15)) }
    }

    fn idle(done: u32) -> Seen {
        Seen {
            file: "job.goo".into(),
            word: Word::Silent,
            selected: Some(true),
            z_mm: Some(0.2),
            done,
            last_layer_read: false,
            since: None,
        }
    }

    fn finished(e: &End) -> bool {
        matches!(e, End::Finished { .. })
    }

    #[test]
    fn the_printers_own_word_decides() {
        let mut s = idle(1);
        s.word = Word::Complete;
        s.selected = Some(false);
        assert_eq!(judge(&plan(), &s), End::Finished { how: "the printer reported job.goo complete".into() });
        s.word = Word::Stopped(": resin low".into());
        let End::Interrupted { reason } = judge(&plan(), &s) else { panic!() };
        assert_eq!(reason, "the print was stopped at the printer after layer 1 of 4: resin low");
    }

    #[test]
    fn idle_at_the_top_with_the_file_selected_after_the_layers_time_is_finished() {
        // Last seen on layer 2 of 4 (layers 3.. not started), 6 printer s ago: layer 3 takes 5 s.
        let mut s = idle(2);
        s.since = Some(Since { unstarted: 3, ago_s: 6.0, what: "the last status".into() });
        let e = judge(&plan(), &s);
        let End::Finished { how } = &e else { panic!("{e:?}") };
        assert!(
            how.starts_with("idle with job.goo selected, Z at the last layer's height (0.200 mm)"),
            "{how}"
        );
        assert!(how.contains("remaining layers' time elapsed"), "{how}");
        // The last layer's data seen read is evidence too, without a time or Z.
        let mut s = idle(3);
        s.last_layer_read = true;
        s.z_mm = None;
        let End::Finished { how } = judge(&plan(), &s) else { panic!() };
        assert_eq!(how, "idle with job.goo selected and its byte counter reached the last layer");
    }

    #[test]
    fn what_the_printer_tells_against_a_finish_makes_it_interrupted() {
        let since = |ago_s| Some(Since { unstarted: 3, ago_s, what: "the last status".into() });
        let reason = |s: &Seen| match judge(&plan(), s) {
            End::Interrupted { reason } => reason,
            e => panic!("{e:?}"),
        };
        // Another file or none selected: rebooted or stopped.
        let mut s = idle(2);
        s.since = since(60.0);
        s.selected = Some(false);
        assert!(reason(&s).contains("no longer has job.goo selected"), "{}", reason(&s));
        // Z at the layer below the last: stopped during the last layer.
        let mut s = idle(3);
        s.last_layer_read = true;
        s.z_mm = Some(0.15);
        assert!(reason(&s).contains("below the last layer's 0.200 mm"), "{}", reason(&s));
        // Too little time for the layers left, and Z not told.
        let mut s = idle(2);
        s.since = since(1.0);
        s.z_mm = None;
        assert!(reason(&s).contains("the layers left take 5.0 s"), "{}", reason(&s));
        // No Z and no time: nothing shows the last layer.
        let mut s = idle(2);
        s.z_mm = None;
        assert!(reason(&s).contains("nothing it tells shows the last layer"), "{}", reason(&s));
        // Nothing positional told: not judged finished on time alone.
        let mut s = idle(2);
        s.since = since(60.0);
        s.selected = None;
        s.z_mm = None;
        assert!(reason(&s).contains("cannot be judged"), "{}", reason(&s));
        assert!(reason(&s).starts_with("the printer went idle after layer 2 of 4"), "{}", reason(&s));
    }

    #[test]
    fn the_plate_at_the_last_layer_outweighs_a_printer_faster_than_its_file() {
        // Idle sooner than the layer times say, but the plate went to the last layer's height.
        let mut s = idle(2);
        s.since = Some(Since { unstarted: 3, ago_s: 1.0, what: "the last status".into() });
        let End::Finished { how } = judge(&plan(), &s) else { panic!() };
        assert_eq!(how, "idle with job.goo selected and Z at the last layer's height (0.200 mm)");
        // Without the file's layer times the time says nothing either way.
        let bare = Plan { layers: 4, seconds: &[], top_z: None };
        let mut s = idle(2);
        s.since = Some(Since { unstarted: 3, ago_s: 60.0, what: "the last status".into() });
        assert!(!finished(&judge(&bare, &s)), "the file selected alone is no proof");
    }

    #[test]
    fn z_lifted_above_the_last_layer_counts_as_reached() {
        let mut s = idle(3);
        s.last_layer_read = true;
        s.z_mm = Some(150.0);
        let End::Finished { how } = judge(&plan(), &s) else { panic!() };
        assert!(how.contains("above the last layer's 0.200 mm"), "{how}");
    }
}
