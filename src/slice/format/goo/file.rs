//! The `.goo` file: written layer by layer to a `.part` file and renamed whole, read with its
//! layer offsets indexed.

use super::*;
use crate::job::{LayerError, PrintLayer};
use crate::slice::format::sync::{BackgroundSync, SYNC_EVERY};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::PathBuf;

/// Writes a `.goo` file layer by layer.
pub struct GooWriter {
    out: BufWriter<File>,
    part: PathBuf,
    path: PathBuf,
    header: GooHeader,
    layers: u32,
    written: u64,
    synced_at: u64,
    sync: Option<BackgroundSync>,
}

impl GooWriter {
    /// Start `path` (written as `path.part` until `finish`) with `header`'s display and settings.
    pub fn create(path: &Path, header: GooHeader) -> Result<Self, GooError> {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(".part");
        let part = path.with_file_name(name);
        let io = |error| GooError::Io { path: part.clone(), error };
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&part).map_err(io)?);
        out.write_all(&header.to_bytes()).map_err(io)?;
        let sync = BackgroundSync::start(out.get_ref());
        Ok(GooWriter {
            out,
            part,
            path: path.to_path_buf(),
            header,
            layers: 0,
            written: HEADER_SIZE as u64,
            synced_at: 0,
            sync,
        })
    }

    /// Append one layer: its definition and its image data (`0x55`, chunks, checksum).
    pub fn write_layer(&mut self, def: &LayerDef, image_data: &[u8]) -> Result<(), GooError> {
        // Magic and checksum only: a full decode per layer would cost as much as making it.
        check_image_data(image_data).map_err(|e| GooError::Format {
            path: self.path.clone(),
            what: format!("layer {}: {e}", self.layers),
        })?;
        let io = |error| GooError::Io { path: self.part.clone(), error };
        self.out.write_all(&def.to_bytes()).map_err(io)?;
        self.out.write_all(&(image_data.len() as u32).to_be_bytes()).map_err(io)?;
        self.out.write_all(image_data).map_err(io)?;
        self.out.write_all(b"\r\n").map_err(io)?;
        self.layers += 1;
        self.written += (LAYER_DEF_SIZE + 6 + image_data.len()) as u64;
        if self.written - self.synced_at >= SYNC_EVERY {
            if let Some(s) = &self.sync {
                // What is still in the buffer goes with the next request.
                self.out.flush().map_err(io)?;
                s.request();
            }
            self.synced_at = self.written;
        }
        Ok(())
    }

    /// Append a printer layer (its mask is the image data).
    pub fn write_print_layer(&mut self, layer: &PrintLayer) -> Result<(), GooError> {
        self.write_layer(&LayerDef::from_print(layer), &layer.mask)
    }

    /// Write the ending, rewrite the header with `header` (its layer count set to what was written),
    /// sync, and move the file to its final name.
    pub fn finish(mut self, mut header: GooHeader) -> Result<GooHeader, GooError> {
        header.total_layers = self.layers;
        header.layer_content_offset = HEADER_SIZE as u32;
        let part = self.part.clone();
        let io = |error| GooError::Io { path: part.clone(), error };
        self.out.write_all(&ENDING).map_err(io)?;
        self.out.seek(SeekFrom::Start(0)).map_err(io)?;
        self.out.write_all(&header.to_bytes()).map_err(io)?;
        self.out.flush().map_err(io)?;
        if let Some(mut s) = self.sync.take() {
            s.stop();
        }
        self.out.get_ref().sync_all().map_err(io)?;
        std::fs::rename(&self.part, &self.path).map_err(io)?;
        self.header = header.clone();
        Ok(header)
    }

    /// The header given at creation.
    pub fn header(&self) -> &GooHeader {
        &self.header
    }
}

impl Drop for GooWriter {
    fn drop(&mut self) {
        // An unfinished writer leaves no partial file behind; after `finish` the part is gone already.
        let _ = std::fs::remove_file(&self.part);
    }
}

/// A `.goo` file opened for reading: header parsed, layer offsets indexed, layers read on demand.
pub struct GooReader {
    file: BufReader<File>,
    path: PathBuf,
    header: GooHeader,
    /// Offset of each layer's definition.
    offsets: Vec<u64>,
    /// Offset just past the last layer (where the ending starts).
    layers_end: u64,
}

impl GooReader {
    /// Open `path`, parse the header and index every layer (reading definitions and sizes only).
    pub fn open(path: &Path) -> Result<Self, GooError> {
        let io = |error| GooError::Io { path: path.to_path_buf(), error };
        let fmt = |what: String| GooError::Format { path: path.to_path_buf(), what };
        let f = File::open(path).map_err(io)?;
        let file_len = f.metadata().map_err(io)?.len();
        let mut file = BufReader::with_capacity(1 << 16, f);
        let mut head = vec![0u8; HEADER_SIZE];
        file.read_exact(&mut head).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                fmt(format!("{file_len} bytes is too short for a .goo header ({HEADER_SIZE} bytes)"))
            } else {
                io(e)
            }
        })?;
        let header = GooHeader::from_bytes(&head).map_err(|e| fmt(e.to_string()))?;
        let mut at = header.layer_content_offset as u64;
        // Trust the layer count only as far as the file could hold that many layers.
        let room = file_len / (LAYER_DEF_SIZE as u64 + 4 + 2 + 2);
        let mut offsets = Vec::with_capacity((header.total_layers as u64).min(room) as usize);
        for i in 0..header.total_layers {
            if at + LAYER_DEF_SIZE as u64 + 4 > file_len {
                return Err(fmt(format!("layer {i} at byte {at} runs past the end of the file")));
            }
            offsets.push(at);
            file.seek(SeekFrom::Start(at + LAYER_DEF_SIZE as u64)).map_err(io)?;
            let mut size = [0u8; 4];
            file.read_exact(&mut size).map_err(io)?;
            at += LAYER_DEF_SIZE as u64 + 4 + u32::from_be_bytes(size) as u64 + 2;
        }
        if at + ENDING.len() as u64 != file_len {
            return Err(fmt(format!(
                "layers end at byte {at}; with the 11-byte ending the file should be {} bytes, it is {file_len}",
                at + ENDING.len() as u64
            )));
        }
        file.seek(SeekFrom::Start(at)).map_err(io)?;
        let mut end = [0u8; 11];
        file.read_exact(&mut end).map_err(io)?;
        if end != ENDING {
            return Err(fmt(format!("the ending at byte {at} is not 00 00 00 07 00 00 00 44 4C 50 00")));
        }
        Ok(GooReader { file, path: path.to_path_buf(), header, offsets, layers_end: at })
    }

    /// The parsed header.
    pub fn header(&self) -> &GooHeader {
        &self.header
    }

    /// Number of layers.
    pub fn layer_count(&self) -> u32 {
        self.offsets.len() as u32
    }

    /// Byte span of each layer in the file (definition, image data and delimiters), in order.
    pub(crate) fn layer_spans(&self) -> Vec<std::ops::Range<u64>> {
        let ends = self.offsets.iter().skip(1).copied().chain(std::iter::once(self.layers_end));
        self.offsets.iter().zip(ends).map(|(&a, b)| a..b).collect()
    }

    /// Layer `index`'s definition alone (its image data is not read).
    pub(crate) fn layer_def(&mut self, index: u32) -> Result<LayerDef, GooError> {
        let fmt = |what: String| GooError::Format { path: self.path.clone(), what };
        let Some(&at) = self.offsets.get(index as usize) else {
            return Err(fmt(format!("no layer {index} (the file has {})", self.offsets.len())));
        };
        let io = |error| GooError::Io { path: self.path.clone(), error };
        self.file.seek(SeekFrom::Start(at)).map_err(io)?;
        let mut def = [0u8; LAYER_DEF_SIZE];
        self.file.read_exact(&mut def).map_err(io)?;
        LayerDef::from_bytes(&def)
            .ok_or_else(|| fmt(format!("layer {index}: no 0d 0a after its definition (byte {at})")))
    }

    /// Layer `index`: its definition and image data, every check done (delimiters, checksum, pixels).
    pub fn read_layer(&mut self, index: u32) -> Result<(LayerDef, Vec<u8>), GooError> {
        // The definition leaves the file at the layer's data size field.
        let def = self.layer_def(index)?;
        let fmt = |what: String| GooError::Format { path: self.path.clone(), what };
        let io = |error| GooError::Io { path: self.path.clone(), error };
        let mut size = [0u8; 4];
        self.file.read_exact(&mut size).map_err(io)?;
        let mut data = vec![0u8; u32::from_be_bytes(size) as usize + 2];
        self.file.read_exact(&mut data).map_err(io)?;
        if !data.ends_with(b"\r\n") {
            return Err(fmt(format!("layer {index}: no 0d 0a after its image data")));
        }
        data.truncate(data.len() - 2);
        let pixels = self.header.x_resolution as u64 * self.header.y_resolution as u64;
        verify_image_data(&data, pixels).map_err(|e| fmt(format!("layer {index}: {e}")))?;
        Ok((def, data))
    }
}

impl LayerSource for GooReader {
    fn layer_count(&self) -> u32 {
        GooReader::layer_count(self)
    }

    fn layer(&mut self, index: u32) -> Result<PrintLayer, LayerError> {
        let (def, mask) = self.read_layer(index).map_err(|e| LayerError { index, reason: e.to_string() })?;
        Ok(PrintLayer { mask, ..def.to_print(index) })
    }
}
