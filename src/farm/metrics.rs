//! The farm as Prometheus sees it (`GET /metrics`, OpenMetrics text): jobs and printers by state,
//! each printer's layer, the queue's depth, generate and slice times as histograms, failures by the
//! stage that failed.
//!
//! Encoded by the `prometheus-client` crate. Gauges are read from a [`FarmStatus`] snapshot at each
//! scrape, so they can never disagree with `/api/status`; only what a snapshot does not hold (stage
//! times, failures since start) is kept here.

use super::spool::{JobStage, JobState};
use super::status::{FarmStatus, PrinterState};
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

/// The content type of [`Metrics::render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Bucket bounds for stage times, s: a small shade generates in seconds, a 12K job slices in tens.
const STAGE_BUCKETS: [f64; 12] = [0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0];

/// Every job state a gauge is given for (zeros included, so a series never vanishes).
const JOB_STATES: [JobState; 8] = [
    JobState::Claimed,
    JobState::Generating,
    JobState::Slicing,
    JobState::Queued,
    JobState::Printing,
    JobState::Paused,
    JobState::AtPrinter,
    JobState::Interrupted,
];

/// Every printer state a gauge is given for.
const PRINTER_STATES: [PrinterState; 7] = [
    PrinterState::Starting,
    PrinterState::Idle,
    PrinterState::Printing,
    PrinterState::Paused,
    PrinterState::Stopping,
    PrinterState::Error,
    PrinterState::Stopped,
];

type Labels = Vec<(&'static str, String)>;

/// What the farm counts since start that a status snapshot does not hold.
#[derive(Debug)]
pub struct Metrics {
    generate_seconds: Histogram,
    slice_seconds: Histogram,
    failures: Family<Labels, Counter>,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            generate_seconds: Histogram::new(STAGE_BUCKETS),
            slice_seconds: Histogram::new(STAGE_BUCKETS),
            failures: Family::default(),
        }
    }
}

impl Metrics {
    /// Record how long a generate or slice stage took (other stages are not timed).
    pub fn stage_took(&self, stage: JobStage, seconds: f64) {
        match stage {
            JobStage::Generate => self.generate_seconds.observe(seconds),
            JobStage::Slice => self.slice_seconds.observe(seconds),
            _ => {}
        }
    }

    /// Count a job that failed in `stage` (`None`: a record that does not say).
    pub fn failed(&self, stage: Option<JobStage>) {
        let stage = stage.map_or("unknown", JobStage::as_str);
        self.failures.get_or_create(&vec![("stage", stage.to_string())]).inc();
    }

    /// The exposition of `status` and these counts.
    pub fn render(&self, status: &FarmStatus) -> String {
        let mut r = Registry::with_prefix("lampshade");
        let jobs = Family::<Labels, Gauge>::default();
        for s in JOB_STATES {
            let n = status.queue.iter().filter(|q| q.state == s).count();
            jobs.get_or_create(&vec![("state", s.as_str().to_string())]).set(n as i64);
        }
        r.register("jobs", "Unfinished jobs by state", jobs);
        let finished = Family::<Labels, Counter>::default();
        finished.get_or_create(&vec![("outcome", "done".into())]).inc_by(status.done);
        finished.get_or_create(&vec![("outcome", "failed".into())]).inc_by(status.failed);
        r.register("jobs_finished", "Jobs finished since the daemon started, by outcome", finished);
        let queued = Gauge::<i64>::default();
        queued.set(status.queue.iter().filter(|q| q.printer.is_none()).count() as i64);
        r.register("queue_depth", "Unfinished jobs not on a printer", queued);

        let printers = Family::<Labels, Gauge>::default();
        for s in PRINTER_STATES {
            let n = status.printers.iter().filter(|p| p.state == s).count();
            printers.get_or_create(&vec![("state", s.as_str().to_string())]).set(n as i64);
        }
        r.register("printers", "Printers by state", printers);
        let state = Family::<Labels, Gauge>::default();
        let layer = Family::<Labels, Gauge>::default();
        let layers = Family::<Labels, Gauge>::default();
        for p in &status.printers {
            let at = vec![("printer", p.name.clone())];
            let mut labels = at.clone();
            labels.push(("state", p.state.as_str().to_string()));
            state.get_or_create(&labels).set(1);
            // A printer with no job has no layer (the status keeps the last job's): the series is
            // absent rather than stale.
            if let (Some(_), Some(k), Some(n)) = (&p.job, p.layer, p.layers) {
                layer.get_or_create(&at).set(k as i64 + 1);
                layers.get_or_create(&at).set(n as i64);
            }
        }
        r.register("printer_state", "Each printer's state (1 for the state it is in)", state);
        r.register("printer_layer", "Layers finished of the job on the printer", layer);
        r.register("printer_layers", "Layers of the job on the printer", layers);

        r.register(
            "generate_seconds",
            "Time to generate a job's lithophane, s",
            self.generate_seconds.clone(),
        );
        r.register(
            "slice_seconds",
            "Time to slice a job into its printer's file, s",
            self.slice_seconds.clone(),
        );
        r.register(
            "failures",
            "Jobs failed since the daemon started, by the stage that failed",
            self.failures.clone(),
        );
        let mut out = String::new();
        encode(&mut out, &r).expect("writing to a String cannot fail");
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::farm::status::{PrinterStatus, QueueEntry};

    fn printer(name: &str, state: PrinterState, job: Option<&str>, layer: Option<u32>) -> PrinterStatus {
        PrinterStatus {
            name: name.into(),
            port: "/dev/null".into(),
            profile: "saturn3-ultra".into(),
            material: "m".into(),
            state,
            job: job.map(Into::into),
            layer,
            layers: layer.map(|_| 1605),
            percent: None,
            eta_s: None,
            last_error: None,
            started_at: None,
            started_layer: None,
        }
    }

    #[test]
    fn every_state_has_a_series_and_only_a_printer_with_a_job_has_a_layer() {
        let status = FarmStatus {
            printers: vec![
                printer("a", PrinterState::Printing, Some("j1"), Some(41)),
                printer("b", PrinterState::Idle, None, Some(1604)),
            ],
            queue: vec![
                QueueEntry {
                    id: "j1".into(),
                    state: JobState::Printing,
                    printer: Some("a".into()),
                    copies: "0/1".into(),
                },
                QueueEntry { id: "j2".into(), state: JobState::Queued, printer: None, copies: "0/1".into() },
            ],
            done: 3,
            failed: 1,
            ..FarmStatus::default()
        };
        let m = Metrics::default();
        m.stage_took(JobStage::Slice, 12.5);
        m.failed(Some(JobStage::ReadSurface));
        m.failed(None);
        let text = m.render(&status);
        for line in [
            "lampshade_jobs{state=\"printing\"} 1",
            "lampshade_jobs{state=\"at-printer\"} 0",
            "lampshade_queue_depth 1",
            "lampshade_jobs_finished_total{outcome=\"done\"} 3",
            "lampshade_printers{state=\"paused\"} 0",
            "lampshade_printer_state{printer=\"b\",state=\"idle\"} 1",
            "lampshade_printer_layer{printer=\"a\"} 42",
            "lampshade_printer_layers{printer=\"a\"} 1605",
            "lampshade_slice_seconds_bucket{le=\"10.0\"} 0",
            "lampshade_slice_seconds_bucket{le=\"20.0\"} 1",
            "lampshade_slice_seconds_count 1",
            "lampshade_generate_seconds_count 0",
            "lampshade_failures_total{stage=\"read-surface\"} 1",
            "lampshade_failures_total{stage=\"unknown\"} 1",
        ] {
            assert!(text.lines().any(|l| l == line), "no {line:?} in\n{text}");
        }
        assert!(!text.contains("printer=\"b\"} "), "b has no job, so no layer:\n{text}");
        assert!(text.ends_with("# EOF\n"));
    }
}
