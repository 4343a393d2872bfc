//! Big-endian fixed-width fields, as the header and the layer definitions are laid out.

/// Big-endian field writer into a byte buffer.
pub(super) struct Put(pub(super) Vec<u8>);

impl Put {
    pub(super) fn bool(&mut self, v: bool) {
        self.0.push(v as u8);
    }
    pub(super) fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    pub(super) fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    pub(super) fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_be_bytes());
    }
    /// A fixed-width string field, NUL padded (truncated at a char boundary if too long).
    pub(super) fn str(&mut self, s: &str, width: usize) {
        let mut end = s.len().min(width);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.0.extend_from_slice(&s.as_bytes()[..end]);
        self.0.resize(self.0.len() + width - end, 0);
    }
    pub(super) fn delim(&mut self) {
        self.0.extend_from_slice(b"\r\n");
    }
}

/// Big-endian field reader over a byte slice.
pub(super) struct Get<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl Get<'_> {
    pub(super) fn take(&mut self, n: usize) -> &[u8] {
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        s
    }
    pub(super) fn u8(&mut self) -> u8 {
        self.take(1)[0]
    }
    pub(super) fn bool(&mut self) -> bool {
        self.u8() != 0
    }
    pub(super) fn u16(&mut self) -> u16 {
        u16::from_be_bytes(self.take(2).try_into().unwrap())
    }
    pub(super) fn u32(&mut self) -> u32 {
        u32::from_be_bytes(self.take(4).try_into().unwrap())
    }
    pub(super) fn f32(&mut self) -> f32 {
        f32::from_be_bytes(self.take(4).try_into().unwrap())
    }
    pub(super) fn str(&mut self, width: usize) -> String {
        let raw = self.take(width);
        let end = raw.iter().position(|&c| c == 0).unwrap_or(width);
        String::from_utf8_lossy(&raw[..end]).into_owned()
    }
    pub(super) fn delim(&mut self) -> bool {
        self.take(2) == b"\r\n"
    }
}
