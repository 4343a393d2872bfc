//! `lampshade slice` as one library call: read the mesh, stand it upright, check it, slice it into
//! a `.goo` file with previews, timing each stage. The CLI and the slice bench both call
//! [`slice_file`], so what the bench measures is what users run.

use super::profile::{Material, PrinterProfile};
use super::{
    check_closed, slice_to_file_timed, PreviewRenderer, SliceError, SliceOptions, SliceSummary, SlicedLayer,
};
use crate::litho::StageTime;
use std::path::Path;
use std::time::Instant;

/// What to slice, for whom, and where the job file goes.
#[derive(Clone)]
pub struct SliceFile<'a> {
    /// Closed mesh file (STL, OBJ or PLY).
    pub mesh: &'a Path,
    /// Printer profile.
    pub printer: &'a PrinterProfile,
    /// Material key (written into the header).
    pub material_key: &'a str,
    /// Material settings.
    pub material: &'a Material,
    /// Layer height and anti-aliasing.
    pub opts: SliceOptions,
    /// The job file to write (in the printer's format).
    pub out: &'a Path,
    /// The shade's rim that goes on the plate (a fitting's rim).
    pub plate: crate::litho::fitting::Rim,
    /// Renders the file's previews of the part standing upright (axis +y, front +z), at the sizes
    /// it is given.
    pub render: &'a PreviewRenderer<'a>,
}

/// What [`slice_file`] made and measured.
#[derive(Clone, Debug)]
pub struct SliceRun {
    /// Totals of the slice.
    pub summary: SliceSummary,
    /// How the part was stood upright or turned over, when it had to be.
    pub upright: Option<String>,
    /// Faces of the mesh as read.
    pub faces: usize,
    /// Vertices of the mesh as read.
    pub vertices: usize,
    /// Wall seconds per stage, in order: read, check, previews (overlapped with slicing), slice
    /// (sections, rasterising, encoding and writing, overlapped), finish (header, sync, rename).
    pub stage_seconds: Vec<StageTime>,
}

/// Read `job.mesh`, stand it upright, check it is closed and slice it into `job.out`, passing each
/// layer to `also` too (layer images, a printer link). The previews are rendered alongside the slice.
pub fn slice_file(
    job: &SliceFile,
    also: impl FnMut(&SlicedLayer) -> Result<(), super::SinkError>,
) -> Result<SliceRun, SliceError> {
    let mut stages = Vec::new();
    let mut clock = Instant::now();
    let mut lap = |name: &str, stages: &mut Vec<StageTime>| {
        stages.push(StageTime { stage: name.into(), seconds: clock.elapsed().as_secs_f64() });
        clock = Instant::now();
    };
    let mut mesh = crate::mesh::io::read_mesh(job.mesh)?;
    lap("read", &mut stages);
    let mut upright = super::upright::stand_upright(&mut mesh).map(String::from);
    check_closed(&mesh)?;
    // The previews show the part standing as a lamp, whichever rim it prints from.
    let printed = match job.plate {
        crate::litho::fitting::Rim::Bottom => None,
        crate::litho::fitting::Rim::Top => {
            let mut m = mesh.clone();
            super::upright::turn_over(&mut m);
            let note = "turned over to print from the top rim";
            upright = Some(upright.map_or(note.into(), |u| format!("{u}, then {note}")));
            Some(m)
        }
    };
    lap("check", &mut stages);
    let (summary, timed) = slice_to_file_timed(
        printed.as_ref().unwrap_or(&mesh),
        job.printer,
        job.material_key,
        job.material,
        &job.opts,
        |sizes| (job.render)(&mesh, sizes),
        job.out,
        also,
    )?;
    stages.extend(timed);
    Ok(SliceRun {
        summary,
        upright,
        faces: mesh.face_count(),
        vertices: mesh.vertex_count(),
        stage_seconds: stages,
    })
}
