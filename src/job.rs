//! A print job as a sequence of layers with their exposure and motion: what the slicer makes and
//! the printer streams. Neutral ground between [`crate::slice`] and [`crate::printer`], so neither
//! imports the other's types for it.

/// One layer as the printer executes it.
#[derive(Clone, Debug, PartialEq)]
pub struct PrintLayer {
    /// 0-based layer index.
    pub index: u32,
    /// Height of the layer's top above the plate, mm.
    pub z_mm: f32,
    /// UV exposure, seconds.
    pub exposure_s: f32,
    /// Wait with the light off before exposing, seconds.
    pub light_off_delay_s: f32,
    /// Lift distance after exposure, mm.
    pub lift_mm: f32,
    /// Lift speed, mm/min.
    pub lift_speed_mm_min: f32,
    /// Retract speed, mm/min.
    pub retract_speed_mm_min: f32,
    /// Light PWM, 0..=255.
    pub pwm: u8,
    /// The mask, run-length encoded as a `.goo` layer's image data.
    pub mask: Vec<u8>,
}

impl PrintLayer {
    /// Seconds the layer takes: light-off delay, exposure, lift and retract over the lift distance.
    pub fn seconds(&self) -> f64 {
        let mv = |mm: f32, speed: f32| if speed > 0.0 { (mm.abs() / speed * 60.0) as f64 } else { 0.0 };
        (self.light_off_delay_s + self.exposure_s).max(0.0) as f64
            + mv(self.lift_mm, self.lift_speed_mm_min)
            + mv(self.lift_mm, self.retract_speed_mm_min)
    }
}

/// A source of layers that need not all be in memory at once.
pub trait LayerSource: Send {
    /// Number of layers in the job.
    fn layer_count(&self) -> u32;
    /// Layer `index` (0-based).
    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError>;
}

/// A layer a [`LayerSource`] could not give.
#[derive(Debug, thiserror::Error)]
#[error("layer {index}: {reason}")]
pub struct LayerError {
    /// The layer asked for.
    pub index: u32,
    /// Why it could not be read, naming the file where there is one.
    pub reason: String,
}

/// A job held in memory (tests, small jobs).
impl LayerSource for Vec<PrintLayer> {
    fn layer_count(&self) -> u32 {
        self.len() as u32
    }
    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        self.get(index as usize).cloned().ok_or(LayerError { index, reason: "no such layer".into() })
    }
}
