//! Little-endian fixed-width fields, as every ChiTu record is laid out.

/// Little-endian field writer into a byte buffer.
pub(super) struct Put(pub(super) Vec<u8>);

impl Put {
    pub(super) fn with_capacity(n: usize) -> Put {
        Put(Vec::with_capacity(n))
    }
    pub(super) fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    pub(super) fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub(super) fn zeros(&mut self, n: usize) {
        self.0.resize(self.0.len() + n, 0);
    }
}

/// Little-endian field reader over a record's bytes (the caller has checked its length).
pub(super) struct Get<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl<'a> Get<'a> {
    pub(super) fn new(b: &'a [u8]) -> Get<'a> {
        Get { b, at: 0 }
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let s: [u8; N] = self.b[self.at..self.at + N].try_into().unwrap();
        self.at += N;
        s
    }
    pub(super) fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    pub(super) fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    pub(super) fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    pub(super) fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    pub(super) fn skip(&mut self, n: usize) {
        self.at += n;
    }
}
