//! `direct`: the host is the controller (NanoDLP, Odyssey): masks on a Linux framebuffer, Z and
//! light by G-code to a Marlin / Klipper board (`../shared/specs/real-printers.md` §2).
//!
//! Per layer: `G1 Z… F…` lift and retract as the layer definition says, `M400` and its `ok` (the
//! moves are done), the light-off delay, light on (`spec.light_on`), the exposure on the host's
//! clock × `spec.time_scale`, light off (`spec.light_off`). While a layer exposes, the next mask is
//! decoded from the `.goo` into the one host-side frame; when the board has acknowledged light-off,
//! that frame replaces the exposed mask on the framebuffer at once (with the UV light off the panel
//! shows nothing to the resin, so this is the blank between layers). With `light_on` empty the panel
//! itself is the light: it is blanked when the exposure ends and the mask shown only after the moves.
//!
//! Only plain Marlin answers are needed (`ok`, `Resend:`, `busy:`, `Error:`): any board that
//! answers `ok` to numbered lines will do. A layer is *proven* once the board acknowledged its
//! light-off; after a lost link the driver reconnects, homes (`G28`, which must home away from the
//! vat) and goes on with the first unproven layer, so no layer is exposed twice and none skipped.
//!
//! Whatever the host before it left (a daemon killed mid-exposure leaves the light on: a G-code
//! board holds its last command), every connect first turns the light off and waits for its `ok`
//! (with the panel as the light, blanks it) before anything moves. Across a restart the proof is
//! the print's [`record`], given by the caller in [`JobFile::record`]: written durably before each
//! light-on and after each acknowledged light-off, it proves a layer the farm had no time to save,
//! and a layer whose light-on may have reached the board is never exposed again.

pub mod framebuffer;
pub mod mock;
pub mod record;

use crate::printer::driver::{
    check_configured_resolution, Backoff, CancellationToken, Control, ControlReceiver, DriverError,
    DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, Outcome, PrinterDriver,
    PrinterInfo, Progress, Proof, Start,
};
use crate::printer::link::OpenError;
use crate::printer::marlin::{MarlinClient, MarlinError, MarlinOptions, Reply};
use crate::slice::format::goo::{GooError, GooReader, LayerDef, RleError};
use framebuffer::{changed_spans, lit_spans, FbError, FrameLayout, Framebuffer};
use record::{LightRecord, LightState, RecordError};
use std::ops::Range;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::Instant;

/// The `direct` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(DirectDriver::new(spec)))
}

/// What the host measured about its own promptness, for the bench.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Timings {
    /// Per layer with a successor: from the board's `ok` to light-off until the next mask was
    /// written to the framebuffer.
    pub mask_after_light_off: Vec<Duration>,
}

/// A host-driven printer: a framebuffer and a Marlin-style motion board.
pub struct DirectDriver {
    spec: DriverSpec,
    client: Option<MarlinClient>,
    timings: Arc<Mutex<Timings>>,
    /// The running print's light record, when its caller keeps one.
    record: Option<Arc<Mutex<LightRecord>>>,
}

/// The framebuffer, the job it shows, the frame on the screen and the next one decoded ahead:
/// two frames whatever the job's length.
struct Panel {
    fb: Framebuffer,
    layout: FrameLayout,
    reader: GooReader,
    /// What the screen shows, as last written (meaningful once `screen_known`).
    screen: Vec<u8>,
    /// False until the first whole frame went out (what a device shows at open is unknown) and
    /// after a failed write.
    screen_known: bool,
    /// The next mask, decoded ahead of its turn.
    next: Vec<u8>,
    /// Where `next` differs from `screen`: all that showing it writes.
    spans: Vec<Range<usize>>,
    /// Layer whose mask `next` holds, with its definition.
    holds: Option<(u32, LayerDef)>,
    /// Layer whose mask is on the screen, with its definition.
    shown: Option<(u32, LayerDef)>,
}

impl Panel {
    fn new(fb: Framebuffer, layout: FrameLayout, reader: GooReader) -> Panel {
        let len = fb.geometry().frame_len();
        Panel {
            fb,
            layout,
            reader,
            screen: vec![0; len],
            screen_known: false,
            next: vec![0; len],
            spans: Vec::new(),
            holds: None,
            shown: None,
        }
    }

    /// Where `next` differs from the screen (everything while the screen is unknown).
    fn diff_next(&mut self) {
        if self.screen_known {
            changed_spans(&self.screen, &self.next, self.layout.geometry.stride as usize, &mut self.spans);
        } else {
            self.spans.clear();
            self.spans.push(0..self.next.len());
        }
    }

    /// Decode layer `k` into the next frame and find what showing it changes; its definition.
    fn prepare(&mut self, k: u32) -> Result<LayerDef, PanelError> {
        let (def, rle) = self.reader.read_layer(k)?;
        self.holds = None;
        self.layout
            .write_mask(&rle, &mut self.next)
            .map_err(|source| PanelError::Mask { layer: k, source })?;
        self.diff_next();
        self.holds = Some((k, def.clone()));
        Ok(def)
    }

    /// Layer `k`'s definition, its mask on the screen or in the next frame (decoded unless it is).
    fn layer(&mut self, k: u32) -> Result<LayerDef, PanelError> {
        match (&self.shown, &self.holds) {
            (Some((s, def)), _) if *s == k => Ok(def.clone()),
            (_, Some((h, def))) if *h == k => Ok(def.clone()),
            _ => self.prepare(k),
        }
    }

    /// Put layer `k` on the screen: only the bytes that differ from what it shows are written.
    fn show(&mut self, k: u32) -> Result<(), PanelError> {
        if self.shown.as_ref().is_some_and(|(s, _)| *s == k) {
            return Ok(());
        }
        if self.holds.as_ref().is_none_or(|(h, _)| *h != k) {
            self.prepare(k)?;
        }
        if let Err(e) = self.fb.write_spans(&self.next, &self.spans) {
            self.screen_known = false;
            self.shown = None;
            return Err(e.into());
        }
        // The written frame is the screen now; the old one is the buffer the next mask goes into.
        std::mem::swap(&mut self.screen, &mut self.next);
        self.screen_known = true;
        self.shown = self.holds.take();
        self.spans.clear();
        Ok(())
    }

    /// Black screen (only what is lit is written).
    fn blank(&mut self) -> Result<(), PanelError> {
        self.shown = None;
        let stride = self.layout.geometry.stride as usize;
        let r = if self.screen_known {
            let mut lit = Vec::new();
            lit_spans(&self.screen, stride, &mut lit);
            self.fb.zero_spans(&lit).map(|()| {
                for s in lit {
                    self.screen[s].fill(0);
                }
            })
        } else {
            self.fb.blank().map(|()| self.screen.fill(0))
        };
        self.screen_known = r.is_ok();
        // A mask decoded ahead was compared with the screen as it was.
        if self.holds.is_some() {
            self.diff_next();
        }
        Ok(r?)
    }
}

type SharedPanel = Arc<Mutex<Panel>>;

/// Why the panel could not show or decode a layer.
#[derive(Debug, thiserror::Error)]
enum PanelError {
    /// The `.goo` could not give the layer.
    #[error(transparent)]
    Read(#[from] GooError),
    /// The layer's mask does not decode into the frame.
    #[error("layer {layer}: {source}")]
    Mask { layer: u32, source: RleError },
    /// Writing the framebuffer failed.
    #[error(transparent)]
    Framebuffer(#[from] FbError),
    /// The thread decoding ahead died.
    #[error("decoding the next layer failed: {0}")]
    Task(#[from] tokio::task::JoinError),
}

/// Run `f` on the panel off the async threads (decoding and writing a 12K frame takes tens of ms).
async fn on_panel<T: Send + 'static>(
    panel: &SharedPanel,
    f: impl FnOnce(&mut Panel) -> T + Send + 'static,
) -> T {
    let p = panel.clone();
    tokio::task::spawn_blocking(move || {
        let mut guard = p.lock().unwrap_or_else(|e| e.into_inner());
        f(&mut guard)
    })
    .await
    .expect("panel task panicked")
}

/// Why a layer did not finish.
enum Fail {
    /// The link is gone: reconnect and go on.
    Link(String),
    /// The board reported an error: pause with its words.
    Board(String),
    /// Stop requested while exposing.
    Stopped,
    /// Anything else ends the print.
    Fatal(DriverError),
    /// The board acknowledged the light-on, so the layer is exposed (perhaps cut short) and is
    /// never exposed again; then `cause` ended the exposure.
    AfterLightOn {
        /// What ended it.
        cause: Box<Fail>,
        /// How long the host saw the light on before `cause`.
        lit: Duration,
    },
    /// The link went while the light-on was on its way: whether the light went on is unknown.
    LightUnknown(String),
    /// The print's record could not be written ahead of a light-on: nothing was lit; pause.
    Record(String),
}

/// What to do after a pause.
enum AfterPause {
    Resume,
    Stop,
    Detach,
}

impl DirectDriver {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> DirectDriver {
        DirectDriver { spec, client: None, timings: Arc::new(Mutex::new(Timings::default())), record: None }
    }

    /// What the host measured so far.
    pub fn timings(&self) -> Timings {
        self.timings.lock().map(|t| t.clone()).unwrap_or_default()
    }

    fn err(&self, kind: ErrorKind, msg: impl Into<String>) -> DriverError {
        DriverError::new(&self.spec.name, kind, msg)
    }

    fn port(&self) -> String {
        self.spec.port.to_string_lossy().into_owned()
    }

    fn scaled(&self, s: f32) -> Duration {
        Duration::from_secs_f64((s as f64 * self.spec.time_scale).max(0.0))
    }

    /// Open the framebuffer and fit the job onto it; a `Display` error naming the device otherwise.
    fn open_panel(&self, job: &JobFile) -> Result<Panel, DriverError> {
        let Some(path) = &self.spec.framebuffer else {
            return Err(self.err(
                ErrorKind::Display,
                "no framebuffer configured (`framebuffer = \"/dev/fb0\"`, --framebuffer)",
            ));
        };
        let fb = Framebuffer::open(path, self.spec.fb_geometry.as_deref())
            .map_err(|e| self.err(ErrorKind::Display, e.to_string()))?;
        let layout = FrameLayout::new(job.resolution, fb.geometry()).map_err(|e| {
            let detail = e.to_string();
            self.err(ErrorKind::Display, FbError::Geometry { path: path.clone(), detail }.to_string())
        })?;
        let reader = GooReader::open(&job.path).map_err(|e| self.err(ErrorKind::Job, e.to_string()))?;
        Ok(Panel::new(fb, layout, reader))
    }

    async fn open_client(&self) -> Result<MarlinClient, MarlinError> {
        let t0 = Instant::now();
        loop {
            match MarlinClient::connect(&self.port(), self.spec.baud, MarlinOptions::default()).await {
                // A client just closed releases the port from its own threads: wait briefly.
                Err(MarlinError::Open(OpenError::Busy { .. })) if t0.elapsed() < Duration::from_secs(3) => {
                    tokio::time::sleep(Duration::from_millis(100)).await
                }
                r => return r,
            }
        }
    }

    async fn ensure_client(&mut self) -> Result<&mut MarlinClient, DriverError> {
        if self.client.is_none() {
            let c = self.open_client().await.map_err(|e| self.err(ErrorKind::Connect, e.to_string()))?;
            self.client = Some(c);
        }
        Ok(self.client.as_mut().expect("client just opened"))
    }

    async fn drop_client(&mut self) {
        if let Some(c) = self.client.take() {
            c.close().await;
        }
    }

    /// Send one command; link loss, a halt or an `Error:` about it become a [`Fail`].
    async fn cmd(&mut self, c: &str, timeout: Option<Duration>) -> Result<Reply, Fail> {
        let client = self.client.as_mut().ok_or_else(|| Fail::Link("not connected".into()))?;
        let r = match timeout {
            Some(t) => client.command_within(c, t).await,
            None => client.command(c).await,
        };
        match r {
            Ok(reply) if reply.errors.is_empty() => Ok(reply),
            Ok(reply) => Err(Fail::Board(format!("{c}: {}", reply.errors.join("; ")))),
            Err(MarlinError::Halted { msg, .. }) => Err(Fail::Board(msg)),
            Err(e) => Err(Fail::Link(e.to_string())),
        }
    }

    /// Wait for a motion the board reports done with its `ok`, allowing for busy-less boards.
    fn motion_timeout(&self, move_s: f64) -> Duration {
        Duration::from_secs_f64(5.0 + 3.0 * move_s * self.spec.time_scale.max(0.0))
    }

    /// Reconnect with back-off until `spec.reconnect_for` runs out (`Ok(false)`: shutdown came).
    async fn reconnect(
        &mut self,
        reason: String,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<bool, DriverError> {
        self.drop_client().await;
        let mut backoff = Backoff::new(Duration::from_millis(100), self.spec.reconnect_for);
        let mut why = reason;
        loop {
            backoff.announce(events, &why);
            // The board may still be resetting: wait before the first try too.
            if !backoff.pause(shutdown).await {
                return Ok(false);
            }
            match self.open_client().await {
                Ok(c) => {
                    self.client = Some(c);
                    let _ = events.send(DriverEvent::Reconnected);
                    return Ok(true);
                }
                Err(e) if !backoff.exhausted() => why = e.to_string(),
                Err(e) => {
                    return Err(self.err(
                        ErrorKind::Link,
                        format!(
                            "lost the board on {} and could not reconnect within {:.0} s: {e}",
                            self.port(),
                            self.spec.reconnect_for.as_secs_f64()
                        ),
                    ))
                }
            }
        }
    }

    /// Light off, waiting for its `ok`; with the panel as the light (`light_on` empty), a black
    /// panel (`panel`, or the configured framebuffer when no job is open). Whatever a host before
    /// this one left lit goes dark here, before anything moves.
    async fn darken(&mut self, panel: Option<&SharedPanel>) -> Result<(), Fail> {
        if !self.spec.light_on.trim().is_empty() {
            let off = self.spec.light_off.clone();
            return self.cmd(&off, None).await.map(|_| ());
        }
        let blanked = match (panel, self.spec.framebuffer.clone()) {
            (Some(p), _) => on_panel(p, |p| p.blank()).await.map_err(|e| e.to_string()),
            (None, Some(path)) => {
                let geometry = self.spec.fb_geometry.clone();
                tokio::task::spawn_blocking(move || {
                    Framebuffer::open(&path, geometry.as_deref()).and_then(|mut fb| fb.blank())
                })
                .await
                .map_err(|e| e.to_string())
                .and_then(|r| r.map_err(|e| e.to_string()))
            }
            (None, None) => Ok(()),
        };
        blanked.map_err(|e| Fail::Fatal(self.err(ErrorKind::Display, format!("cannot black the panel: {e}"))))
    }

    /// Write to the print's record off the async threads (an fsync takes milliseconds); `None`
    /// when the print keeps none.
    fn write_record(
        &self,
        f: impl FnOnce(&mut LightRecord) -> Result<(), RecordError> + Send + 'static,
    ) -> Option<tokio::task::JoinHandle<Result<(), RecordError>>> {
        let r = self.record.clone()?;
        Some(tokio::task::spawn_blocking(move || f(&mut r.lock().unwrap_or_else(|e| e.into_inner()))))
    }

    /// Open the print's record ([`JobFile::record`]): afresh for a new print; for a resumed one,
    /// first what it proves. `next` moves past layers it proves finished (reported finished, so
    /// the caller saves them); a layer that may have been lit ends the print, the outcome returned.
    /// `light` says whether the light is off now, for the reason.
    async fn open_record(
        &mut self,
        job: &JobFile,
        start: Start,
        next: &mut u32,
        light: &str,
        events: &EventSender,
    ) -> Result<Option<Outcome>, DriverError> {
        self.record = None;
        let Some(path) = job.record.clone() else { return Ok(None) };
        let print = job.print_id.clone();
        let opened = if start == Start::Beginning {
            let p = path.clone();
            let r = tokio::task::spawn_blocking(move || LightRecord::begin(&p, &print)).await;
            match r.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string())) {
                Ok(r) => r,
                Err(e) => return Err(self.err(ErrorKind::Storage, format!("{e}; nothing was lit"))),
            }
        } else {
            let from = *next;
            let interrupted = |last: Option<u32>, why: String| {
                Ok(Some(Outcome::Interrupted { last_finished: last, reason: format!("{why}; {light}") }))
            };
            let unknown = format!("whether layer {from} was lit is unknown, so it is not exposed again");
            let p = path.clone();
            let read = tokio::task::spawn_blocking(move || LightRecord::read(&p, &print)).await;
            let state = match read.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string())) {
                Ok(Some(s)) => s,
                Ok(None) => {
                    let why = format!("no light record of print {} in {}", job.print_id, path.display());
                    return interrupted(from.checked_sub(1), format!("{why}: {unknown}"));
                }
                Err(e) => return interrupted(from.checked_sub(1), format!("{e}: {unknown}")),
            };
            if let LightState::MaybeLit(k) = state {
                if k >= from {
                    return interrupted(
                        state.last_finished(),
                        format!(
                            "layer {k}'s light-on was sent before the host stopped and its light-off was \
                             never acknowledged: it may have been exposed, so it is not exposed again"
                        ),
                    );
                }
            }
            if let Some(k) = state.last_finished().filter(|&k| k >= from) {
                let said = from.checked_sub(1).map_or("none".into(), |l| l.to_string());
                let _ = events.send(DriverEvent::Note(format!(
                    "the print's light record proves layer {k} finished (its light-off acknowledged; \
                     the host's state said {said}): going on from layer {}",
                    k + 1
                )));
                *next = (k + 1).min(job.layers);
                let _ = events.send(DriverEvent::LayerFinished(Progress {
                    layer: k + 1,
                    total: job.layers,
                    elapsed: Duration::ZERO,
                    eta: None,
                }));
            }
            let p = path.clone();
            let r = tokio::task::spawn_blocking(move || LightRecord::reopen(&p)).await;
            match r.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string())) {
                Ok(r) => r,
                Err(e) => return interrupted(next.checked_sub(1), format!("{e}: layers cannot be recorded")),
            }
        };
        self.record = Some(Arc::new(Mutex::new(opened)));
        Ok(None)
    }

    /// Home, then go to layer `k`'s height: lift and retract as its definition says, `M400`.
    async fn move_to_layer(&mut self, def: &LayerDef, home: bool) -> Result<(), Fail> {
        if home {
            self.cmd("G90", None).await?;
            let t = self.motion_timeout(120.0);
            self.cmd("G28", Some(t)).await?;
        }
        let speed = |v: f32| if v > 0.0 { format!(" F{v}") } else { String::new() };
        let secs = |mm: f32, v: f32| if v > 0.0 { (mm.abs() / v * 60.0) as f64 } else { 0.0 };
        let mut move_s = 0.0;
        if def.lift_mm > 0.0 {
            let up = def.z_mm + def.lift_mm;
            self.cmd(&format!("G1 Z{up:.3}{}", speed(def.lift_speed)), None).await?;
            move_s += secs(def.lift_mm, def.lift_speed);
        }
        self.cmd(&format!("G1 Z{:.3}{}", def.z_mm, speed(def.retract_speed)), None).await?;
        move_s += secs(def.lift_mm.max(def.retract_mm), def.retract_speed);
        let t = self.motion_timeout(move_s + if home { 120.0 } else { 0.0 });
        self.cmd("M400", Some(t)).await?;
        Ok(())
    }

    /// Wait `d` on the host clock, listening to the board and for a stop.
    async fn wait_listening(
        &mut self,
        d: Duration,
        control: &mut ControlReceiver,
        pause: &mut bool,
        open: &mut bool,
    ) -> Result<(), Fail> {
        let deadline = Instant::now() + d;
        loop {
            let client = self.client.as_mut().ok_or_else(|| Fail::Link("not connected".into()))?;
            tokio::select! {
                r = client.listen_until(deadline) => return match r {
                    Ok(None) => Ok(()),
                    Ok(Some(words)) => Err(Fail::Board(words)),
                    Err(e) => Err(Fail::Link(e.to_string())),
                },
                c = control.recv(), if *open => match c {
                    Some(Control::Stop) => return Err(Fail::Stopped),
                    Some(Control::Pause) => *pause = true,
                    Some(Control::Resume) => *pause = false,
                    // The host prints every layer itself: it knows when the print is done.
                    Some(Control::Printed) => {}
                    None => *open = false,
                },
            }
        }
    }

    /// Expose layer `k` (its mask shown unless the panel is the light); the next mask is prepared
    /// meanwhile and shown once the light is off. Once the light-on is acknowledged every failure
    /// comes as [`Fail::AfterLightOn`]: the layer is exposed and must not be exposed again.
    #[allow(clippy::too_many_arguments)]
    async fn expose(
        &mut self,
        panel: &SharedPanel,
        k: u32,
        def: &LayerDef,
        layers: u32,
        control: &mut ControlReceiver,
        pause: &mut bool,
        open: &mut bool,
        events: &EventSender,
    ) -> Result<(), Fail> {
        let panel_light = self.spec.light_on.trim().is_empty();
        let name = self.spec.name.clone();
        let fatal = |e: PanelError| Fail::Fatal(DriverError::new(&name, ErrorKind::Display, e.to_string()));
        // The light-off delay lets the resin settle after the moves: nothing is lit during it.
        let off_delay = self.scaled(def.off_time_s);
        self.wait_listening(off_delay, control, pause, open).await?;
        // Written ahead, durably: a crash from here on leaves layer k "may have been lit".
        if let Some(w) = self.write_record(move |r| r.lit(k)) {
            let r = w.await.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string()));
            r.map_err(|e| Fail::Record(format!("{e}; layer {k} is not lit before it can be recorded")))?;
        }
        if panel_light {
            on_panel(panel, move |p| p.show(k)).await.map_err(&fatal)?;
        } else {
            let on = self.spec.light_on.clone();
            match self.cmd(&on, None).await {
                Ok(_) => {}
                // The line may have reached the board: never expose this layer again blind.
                Err(Fail::Link(why)) => return Err(Fail::LightUnknown(why)),
                Err(e) => return Err(e),
            }
        }
        let lit = Instant::now();
        let after_light_on = |cause: Fail| Fail::AfterLightOn { cause: Box::new(cause), lit: lit.elapsed() };
        let _ = events.send(DriverEvent::LayerStarted(k));
        let next = (k + 1 < layers).then_some(k + 1);
        let prepare = next.map(|n| {
            let p = panel.clone();
            tokio::task::spawn_blocking(move || p.lock().unwrap_or_else(|e| e.into_inner()).prepare(n))
        });
        let exposure = self.scaled(def.exposure_s);
        let waited = self.wait_listening(exposure.saturating_sub(lit.elapsed()), control, pause, open).await;
        // Layer k's light-off is recorded as soon as it is done, while the next mask goes up.
        let off_recorded;
        if panel_light {
            let r = on_panel(panel, |p| p.blank()).await;
            off_recorded = r.as_ref().ok().and_then(|_| self.write_record(move |rec| rec.off(k)));
            waited.map_err(after_light_on)?;
            r.map_err(|e| after_light_on(fatal(e)))?;
        } else {
            if let Err(Fail::Link(why)) = waited {
                // The board is gone with the light perhaps still on: the mask stays up to the
                // planned end and then goes black, so the layer gets at most its exposure.
                let cut = after_light_on(Fail::Link(why));
                tokio::time::sleep(exposure.saturating_sub(lit.elapsed())).await;
                let _ = on_panel(panel, |p| p.blank()).await;
                return Err(cut);
            }
            let off = self.spec.light_off.clone();
            // Light off before anything else, whatever ended the exposure.
            let r = self.cmd(&off, None).await;
            if let Err(Fail::Link(why)) = r {
                let _ = on_panel(panel, |p| p.blank()).await;
                return Err(after_light_on(Fail::Link(why)));
            }
            off_recorded = r.as_ref().ok().and_then(|_| self.write_record(move |rec| rec.off(k)));
            waited.map_err(after_light_on)?;
            r.map_err(after_light_on)?;
        }
        let off_at = Instant::now();
        if let (Some(n), Some(prep)) = (next, prepare) {
            let r = prep.await.map_err(|e| after_light_on(fatal(e.into())))?;
            r.map_err(|e| after_light_on(fatal(e)))?;
            if !panel_light {
                on_panel(panel, move |p| p.show(n)).await.map_err(|e| after_light_on(fatal(e)))?;
                if let Ok(mut t) = self.timings.lock() {
                    t.mask_after_light_off.push(off_at.elapsed());
                }
            }
        }
        if let Some(w) = off_recorded {
            let r = w.await.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string()));
            if let Err(e) = r {
                // Not a danger: lost, the record errs on the safe side (a crash now interrupts).
                let _ = events.send(DriverEvent::Note(format!("layer {k}: {e}")));
            }
        }
        Ok(())
    }

    /// Light off and a black screen, as far as the board and panel let us (stop, pause, error).
    async fn go_dark(&mut self, panel: &SharedPanel) {
        if !self.spec.light_on.trim().is_empty() && self.client.is_some() {
            let off = self.spec.light_off.clone();
            let _ = self.cmd(&off, None).await;
        }
        let _ = on_panel(panel, |p| p.blank()).await;
    }

    /// Lift the plate clear after the last layer, a stop or a shutdown (best effort).
    async fn lift(&mut self, def: Option<&LayerDef>) {
        let Some(def) = def else { return };
        if self.client.is_none() {
            return;
        }
        let up = def.z_mm + def.lift_mm.max(1.0);
        let speed = if def.lift_speed > 0.0 { format!(" F{}", def.lift_speed) } else { String::new() };
        if self.cmd(&format!("G1 Z{up:.3}{speed}"), None).await.is_ok() {
            let t = self.motion_timeout((def.lift_mm.max(1.0) / def.lift_speed.max(1.0) * 60.0) as f64);
            let _ = self.cmd("M400", Some(t)).await;
        }
    }

    /// Wait in a pause for resume, stop or shutdown.
    async fn paused(
        &mut self,
        control: &mut ControlReceiver,
        open: &mut bool,
        shutdown: &CancellationToken,
    ) -> AfterPause {
        loop {
            tokio::select! {
                c = control.recv(), if *open => match c {
                    Some(Control::Resume) => return AfterPause::Resume,
                    Some(Control::Stop) => return AfterPause::Stop,
                    Some(Control::Pause) | Some(Control::Printed) => {}
                    None => *open = false,
                },
                _ = shutdown.cancelled() => return AfterPause::Detach,
            }
        }
    }

    /// After the link went while the light-on was unanswered: blank the panel, reconnect to turn
    /// the light off, and report the print `interrupted` rather than expose the layer twice.
    async fn light_unknown(
        &mut self,
        panel: &SharedPanel,
        k: u32,
        why: String,
        last: Option<u32>,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Outcome {
        let _ = on_panel(panel, |p| p.blank()).await;
        let back = match self.reconnect(why.clone(), events, shutdown).await {
            Ok(true) => {
                let off = self.spec.light_off.clone();
                match self.cmd(&off, None).await {
                    Ok(_) => "the board is back and the light off".to_string(),
                    Err(_) => "the board came back but did not take the light-off".to_string(),
                }
            }
            Ok(false) => "shutdown came before the board answered again".to_string(),
            Err(e) => e.message,
        };
        Outcome::Interrupted {
            last_finished: last,
            reason: format!(
                "the link to the board on {} was lost while the light went on for layer {k} ({why}): \
                 whether it was exposed is unknown, so it is not exposed again; {back}",
                self.port()
            ),
        }
    }

    #[allow(clippy::too_many_arguments)]
    async fn run(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        // The framebuffer first: a missing or too small one refuses the job before the board moves.
        let panel: SharedPanel = Arc::new(Mutex::new(self.open_panel(job)?));
        let info = self.connect().await?;
        let _ = events.send(DriverEvent::Connected(info));
        let panel_light = self.spec.light_on.trim().is_empty();
        // A host before this one (killed mid-exposure) may have left the light on: it goes off,
        // acknowledged, before the record is read and before anything moves.
        let dark = self.darken(Some(&panel)).await;
        let light = match &dark {
            Ok(()) if panel_light => "the panel is black now".to_string(),
            Ok(()) => "the light is off now (the board acknowledged it)".to_string(),
            Err(Fail::Board(words)) => format!("the board refused the light-off: {words}"),
            Err(Fail::Link(why)) => format!("the light-off went unanswered ({why})"),
            Err(Fail::Fatal(e)) => return Err(e.clone()),
            Err(_) => "the light-off failed".to_string(),
        };
        // Until it is acknowledged the light may still be on: it goes off before any mask goes up.
        let mut light_unsure = dark.is_err();
        let n = job.layers;
        let mut next = match start {
            Start::Beginning => 0,
            Start::Resume { next } => next.min(n),
        };
        if let Some(out) = self.open_record(job, start, &mut next, &light, &events).await? {
            return Ok(out);
        }
        let mut last = next.checked_sub(1);
        let t0 = Instant::now();
        let first = next;
        let mut home = true;
        let mut pause = false;
        let mut open = true;
        let mut current: Option<LayerDef> = None;
        let label: String =
            job.print_id.chars().filter(|c| c.is_ascii_graphic() && !matches!(c, '*' | ';')).collect();
        // Marlin shows it on its screen; the mock names its journal entries after it.
        let _ = self.cmd(&format!("M117 {label}"), None).await;
        while next < n {
            if shutdown.is_cancelled() {
                self.lift(current.as_ref()).await;
                self.go_dark(&panel).await;
                return Ok(Outcome::Detached { last_finished: last });
            }
            while let Ok(c) = control.try_recv() {
                match c {
                    Control::Pause => pause = true,
                    Control::Resume => pause = false,
                    Control::Printed => {}
                    Control::Stop => {
                        self.lift(current.as_ref()).await;
                        self.go_dark(&panel).await;
                        return Ok(Outcome::Stopped { last_finished: last });
                    }
                }
            }
            if pause {
                self.go_dark(&panel).await;
                let _ = events
                    .send(DriverEvent::Paused { reason: "paused on request".into(), printer_error: false });
                match self.paused(&mut control, &mut open, &shutdown).await {
                    AfterPause::Resume => {
                        pause = false;
                        let _ = events.send(DriverEvent::Resumed);
                    }
                    AfterPause::Stop => return Ok(Outcome::Stopped { last_finished: last }),
                    AfterPause::Detach => return Ok(Outcome::Detached { last_finished: last }),
                }
            }
            let k = next;
            let moved: Result<LayerDef, Fail> = async {
                if self.client.is_none() {
                    return Err(Fail::Link("not connected".into()));
                }
                if light_unsure {
                    self.darken(Some(&panel)).await?;
                    light_unsure = false;
                }
                let def = on_panel(&panel, move |p| p.layer(k)).await.map_err(|e| {
                    Fail::Fatal(DriverError::new(&self.spec.name, ErrorKind::Job, e.to_string()))
                })?;
                if !panel_light {
                    // With the light off the mask may go up before the moves.
                    let name = self.spec.name.clone();
                    on_panel(&panel, move |p| p.show(k)).await.map_err(|e| {
                        Fail::Fatal(DriverError::new(&name, ErrorKind::Display, e.to_string()))
                    })?;
                }
                self.move_to_layer(&def, home).await?;
                home = false;
                Ok(def)
            }
            .await;
            // A layer whose light-on the board acknowledged is done, however its exposure ended:
            // the error carries its definition then.
            let res: Result<LayerDef, (Fail, Option<LayerDef>)> = match moved {
                Err(e) => Err((e, None)),
                Ok(def) => {
                    match self.expose(&panel, k, &def, n, &mut control, &mut pause, &mut open, &events).await
                    {
                        Ok(()) => Ok(def),
                        Err(Fail::AfterLightOn { cause, lit }) => {
                            let planned = self.scaled(def.exposure_s);
                            if lit + Duration::from_millis(1) < planned {
                                let _ = events.send(DriverEvent::Note(format!(
                                "layer {k}: exposure cut {:.2} s into its {:.2} s ({}); it counts as exposed and is not exposed again",
                                lit.as_secs_f64(),
                                planned.as_secs_f64(),
                                match cause.as_ref() {
                                    Fail::Link(_) => "link lost; the mask stayed up to the planned end",
                                    Fail::Board(_) => "board error",
                                    Fail::Stopped => "stop",
                                    _ => "display error",
                                }
                            )));
                            }
                            Err((*cause, Some(def)))
                        }
                        Err(e) => Err((e, None)),
                    }
                }
            };
            let exposed = match &res {
                Ok(def) => Some(def.clone()),
                Err((_, def)) => def.clone(),
            };
            if let Some(def) = exposed {
                current = Some(def);
                last = Some(k);
                next = k + 1;
                let done = next - first;
                let elapsed = t0.elapsed();
                let eta = (done > 0).then(|| elapsed.mul_f64((n - next) as f64 / done as f64));
                let _ =
                    events.send(DriverEvent::LayerFinished(Progress { layer: next, total: n, elapsed, eta }));
            }
            let Err((fail, _)) = res else { continue };
            match fail {
                Fail::Stopped => {
                    self.lift(current.as_ref()).await;
                    self.go_dark(&panel).await;
                    return Ok(Outcome::Stopped { last_finished: last });
                }
                Fail::Fatal(e) => {
                    self.go_dark(&panel).await;
                    return Err(e.after(last));
                }
                Fail::LightUnknown(why) => {
                    return Ok(self.light_unknown(&panel, k, why, last, &events, &shutdown).await);
                }
                Fail::Link(reason) => {
                    if !self.reconnect(reason, &events, &shutdown).await.map_err(|e| e.after(last))? {
                        return Ok(Outcome::Detached { last_finished: last });
                    }
                    home = true;
                    light_unsure = true;
                }
                Fail::Record(words) => {
                    // Nothing was lit: wait for the operator (space freed), then try the layer again.
                    self.go_dark(&panel).await;
                    let _ = events.send(DriverEvent::Paused { reason: words, printer_error: false });
                    match self.paused(&mut control, &mut open, &shutdown).await {
                        AfterPause::Resume => {
                            pause = false;
                            let _ = events.send(DriverEvent::Resumed);
                        }
                        AfterPause::Stop => return Ok(Outcome::Stopped { last_finished: last }),
                        AfterPause::Detach => return Ok(Outcome::Detached { last_finished: last }),
                    }
                }
                Fail::Board(words) => {
                    self.go_dark(&panel).await;
                    let _ = events.send(DriverEvent::Paused { reason: words, printer_error: true });
                    match self.paused(&mut control, &mut open, &shutdown).await {
                        AfterPause::Resume => {
                            // Marlin leaves its stopped state on M999; then home and go on.
                            let _ = self.cmd("M999", None).await;
                            home = true;
                            pause = false;
                            let _ = events.send(DriverEvent::Resumed);
                        }
                        AfterPause::Stop => return Ok(Outcome::Stopped { last_finished: last }),
                        AfterPause::Detach => return Ok(Outcome::Detached { last_finished: last }),
                    }
                }
                Fail::AfterLightOn { .. } => unreachable!("unwrapped above"),
            }
        }
        self.lift(current.as_ref()).await;
        self.go_dark(&panel).await;
        Ok(Outcome::Finished)
    }
}

#[async_trait::async_trait]
impl PrinterDriver for DirectDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::Direct
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        let fb = self.spec.framebuffer.as_ref().map(|p| p.display().to_string()).unwrap_or_default();
        let client = self.ensure_client().await?;
        // Marlin and Klipper name themselves in M115; a board that does not still drives fine.
        let lines = client.command("M115").await.map(|r| r.lines).unwrap_or_default();
        let field = |key: &str| {
            lines.iter().find_map(|l| {
                let at = l.find(key)? + key.len();
                let rest = &l[at..];
                let end = rest
                    .find(" SOURCE_CODE_URL")
                    .or_else(|| rest.find(" PROTOCOL_VERSION"))
                    .unwrap_or(rest.len());
                let v = rest[..end].split(" MACHINE_TYPE:").next().unwrap_or("").trim();
                Some(v.to_string())
            })
        };
        Ok(PrinterInfo {
            model: field("MACHINE_TYPE:").unwrap_or_default(),
            firmware: field("FIRMWARE_NAME:").unwrap_or_default(),
            resolution: None,
            detail: format!("motion board on {}, framebuffer {fb}", self.port()),
        })
    }

    /// The framebuffer must hold the job's panel (one or three panel pixels per framebuffer pixel)
    /// and the configured display must be the job's. A G-code board knows nothing of the panel, so
    /// `expected_model` (a profile key) is taken as configured and not asked of the board.
    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        check_configured_resolution(&self.spec, job)?;
        self.open_panel(job).map(|_| ())
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let out = self.run(job, start, events, control, shutdown).await;
        self.drop_client().await;
        self.record = None;
        out
    }

    /// The host is the controller here: its own record of the last layer it saw the board finish
    /// is the proof, once the board answers at all (and the print's light record, read when the
    /// print resumes, may prove a layer more, or end it). Asked first after a restart, it turns off
    /// the light a dead host may have left on.
    async fn proof_of(&mut self, _print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError> {
        self.ensure_client().await?;
        match self.darken(None).await {
            Err(Fail::Link(why)) => {
                let msg = format!("{}: the light-off went unanswered: {why}", self.port());
                return Err(self.err(ErrorKind::Connect, msg));
            }
            Err(Fail::Fatal(e)) => return Err(e),
            // A board in error refuses it: the print's start tries again, and pauses on it.
            _ => {}
        }
        Ok(Proof::Holds(recorded))
    }

    async fn close(&mut self) {
        self.drop_client().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slice::format::goo::{GooHeader, GooWriter, RleEncoder};

    /// A 12x4 job of `n` layers, each with its own pixels, on a 4x4x24 file framebuffer.
    fn panel(dir: &std::path::Path, n: u32) -> Panel {
        let job = dir.join("job.goo");
        let header = GooHeader { x_resolution: 12, y_resolution: 4, total_layers: n, ..GooHeader::default() };
        let mut w = GooWriter::create(&job, header.clone()).unwrap();
        for k in 0..n {
            let mut e = RleEncoder::new();
            for i in 0..48u32 {
                e.run(if (i + k) % 5 < 2 { (40 * k + i) as u8 } else { 0 }, 1);
            }
            w.write_layer(&LayerDef { z_mm: k as f32, ..LayerDef::default() }, &e.finish()).unwrap();
        }
        w.finish(header).unwrap();
        let fb_path = dir.join("fb");
        std::fs::write(&fb_path, vec![0xEEu8; 4 * 4 * 3]).unwrap();
        let fb = Framebuffer::open(&fb_path, Some("4x4x24")).unwrap();
        let layout = FrameLayout::new((12, 4), fb.geometry()).unwrap();
        Panel::new(fb, layout, GooReader::open(&job).unwrap())
    }

    /// Layer `k` decoded whole into a black frame.
    fn whole(p: &mut Panel, k: u32) -> Vec<u8> {
        let (_, rle) = p.reader.read_layer(k).unwrap();
        let mut f = vec![0; p.fb.geometry().frame_len()];
        p.layout.write_mask(&rle, &mut f).unwrap();
        f
    }

    fn on_screen(p: &Panel) -> Vec<u8> {
        let mut f = Vec::new();
        p.fb.read(&mut f).unwrap();
        f
    }

    #[test]
    fn the_screen_shows_each_mask_whole_though_only_changes_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = panel(dir.path(), 5);
        // What the device showed at open (0xEE) is unknown to the panel: the first show is whole.
        p.show(0).unwrap();
        assert_eq!(on_screen(&p), whole(&mut p, 0));
        p.prepare(1).unwrap();
        assert!(p.spans.iter().map(|s| s.len()).sum::<usize>() <= p.next.len());
        p.show(1).unwrap();
        assert_eq!(on_screen(&p), whole(&mut p, 1));
        p.blank().unwrap();
        assert!(on_screen(&p).iter().all(|&b| b == 0));
        p.show(2).unwrap();
        assert_eq!(on_screen(&p), whole(&mut p, 2));
        // Decoded ahead, then the screen went black: showing it must still put all of it up.
        p.prepare(3).unwrap();
        p.blank().unwrap();
        p.show(3).unwrap();
        assert_eq!(on_screen(&p), whole(&mut p, 3));
        assert_eq!(p.layer(3).unwrap().z_mm, 3.0);
        p.show(4).unwrap();
        assert_eq!(on_screen(&p), whole(&mut p, 4));
    }
}
