//! GenICam pixel formats (PFNC, the GenICam Pixel Format Naming Convention 2.x, and the
//! GigE Vision 1.x packed format) as the host reads them: which monochrome formats it
//! takes, their codes, and the unpacking of a camera buffer into a gray [`Pixels`]
//! frame. Pure code, so it is tested without a camera.

use crate::frames::Pixels;

/// A monochrome pixel format a camera can deliver and the host can read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// 8 bits in one byte.
    Mono8,
    /// 10 significant bits in the low bits of a little-endian 16-bit word.
    Mono10,
    /// 12 significant bits in the low bits of a little-endian 16-bit word.
    Mono12,
    /// 12 bits, two pixels in three bytes, the GigE Vision 1.x layout: byte 0 holds
    /// pixel 0's high 8 bits, byte 1 the two low nibbles (pixel 0's in bits 0-3, pixel
    /// 1's in bits 4-7), byte 2 pixel 1's high 8 bits.
    Mono12Packed,
    /// 12 bits, PFNC's packed layout: a little-endian bit stream, pixel 0 in bits 0-11.
    Mono12p,
    /// 16 bits in a little-endian 16-bit word.
    Mono16,
}

/// Every format the host reads, in the order `camera info` lists them.
pub const ALL: [PixelFormat; 6] = [
    PixelFormat::Mono8,
    PixelFormat::Mono10,
    PixelFormat::Mono12,
    PixelFormat::Mono12Packed,
    PixelFormat::Mono12p,
    PixelFormat::Mono16,
];

/// Why a buffer did not unpack.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PixelError {
    /// The buffer is shorter than its frame needs.
    #[error("{format} frame of {width} x {height} needs {needed} bytes, the buffer holds {got}")]
    Short {
        /// The format.
        format: &'static str,
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Bytes the frame needs.
        needed: usize,
        /// Bytes delivered.
        got: usize,
    },
    /// A pixel format code the host does not read.
    #[error("pixel format 0x{code:08x} is not one the host reads (Mono8, Mono10, Mono12, Mono12Packed, Mono12p, Mono16)")]
    Unknown {
        /// The PFNC code.
        code: u32,
    },
}

impl PixelFormat {
    /// The name cameras use (GenICam's `PixelFormat` enumeration entry).
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Mono8 => "Mono8",
            PixelFormat::Mono10 => "Mono10",
            PixelFormat::Mono12 => "Mono12",
            PixelFormat::Mono12Packed => "Mono12Packed",
            PixelFormat::Mono12p => "Mono12p",
            PixelFormat::Mono16 => "Mono16",
        }
    }

    /// The PFNC / GigE Vision code.
    pub fn code(self) -> u32 {
        match self {
            PixelFormat::Mono8 => 0x0108_0001,
            PixelFormat::Mono10 => 0x0110_0003,
            PixelFormat::Mono12 => 0x0110_0005,
            PixelFormat::Mono12Packed => 0x010C_0006,
            PixelFormat::Mono12p => 0x010C_0047,
            PixelFormat::Mono16 => 0x0110_0007,
        }
    }

    /// The format of a PFNC code.
    pub fn from_code(code: u32) -> Result<PixelFormat, PixelError> {
        ALL.into_iter()
            .find(|f| f.code() == code)
            .ok_or(PixelError::Unknown { code })
    }

    /// The format named `name` (as cameras spell it, any case).
    pub fn from_name(name: &str) -> Option<PixelFormat> {
        ALL.into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(name))
    }

    /// Significant bits per pixel.
    pub fn bit_depth(self) -> u8 {
        match self {
            PixelFormat::Mono8 => 8,
            PixelFormat::Mono10 => 10,
            PixelFormat::Mono12 | PixelFormat::Mono12Packed | PixelFormat::Mono12p => 12,
            PixelFormat::Mono16 => 16,
        }
    }

    /// Bytes a `width x height` frame takes (a packed odd pixel count rounds up).
    pub fn frame_bytes(self, width: u32, height: u32) -> usize {
        let n = width as usize * height as usize;
        match self {
            PixelFormat::Mono8 => n,
            PixelFormat::Mono10 | PixelFormat::Mono12 | PixelFormat::Mono16 => 2 * n,
            PixelFormat::Mono12Packed | PixelFormat::Mono12p => (3 * n).div_ceil(2),
        }
    }

    /// The frame in `data` as gray pixels: Mono8 as 8-bit, every other format as 16-bit
    /// words holding the significant bits unscaled (a 12-bit pixel reads 0..=4095).
    pub fn unpack(self, data: &[u8], width: u32, height: u32) -> Result<Pixels, PixelError> {
        let needed = self.frame_bytes(width, height);
        if data.len() < needed {
            return Err(PixelError::Short {
                format: self.name(),
                width,
                height,
                needed,
                got: data.len(),
            });
        }
        let n = width as usize * height as usize;
        let data = &data[..needed];
        Ok(match self {
            PixelFormat::Mono8 => Pixels::Gray8(data.to_vec()),
            PixelFormat::Mono10 | PixelFormat::Mono12 | PixelFormat::Mono16 => {
                let mask = if self == PixelFormat::Mono16 {
                    u16::MAX
                } else {
                    (1u16 << self.bit_depth()) - 1
                };
                Pixels::Gray16(
                    data.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]]) & mask)
                        .collect(),
                )
            }
            PixelFormat::Mono12Packed | PixelFormat::Mono12p => {
                let mut out = Vec::with_capacity(n + 1);
                for b in data.chunks(3) {
                    let b0 = u16::from(b[0]);
                    let b1 = u16::from(*b.get(1).unwrap_or(&0));
                    let b2 = u16::from(*b.get(2).unwrap_or(&0));
                    let (p0, p1) = if self == PixelFormat::Mono12Packed {
                        ((b0 << 4) | (b1 & 0x0F), (b2 << 4) | (b1 >> 4))
                    } else {
                        (b0 | ((b1 & 0x0F) << 8), (b1 >> 4) | (b2 << 4))
                    };
                    out.push(p0);
                    out.push(p1);
                }
                out.truncate(n);
                Pixels::Gray16(out)
            }
        })
    }
}

impl std::fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gray16(p: Pixels) -> Vec<u16> {
        match p {
            Pixels::Gray16(v) => v,
            Pixels::Gray8(_) => panic!("expected 16-bit pixels"),
        }
    }

    /// Packs `pixels` as `format` the way a camera does (the reference the unpacker is
    /// checked against).
    fn pack12(format: PixelFormat, pixels: &[u16]) -> Vec<u8> {
        let mut out = Vec::new();
        for pair in pixels.chunks(2) {
            let p0 = pair[0];
            let p1 = *pair.get(1).unwrap_or(&0);
            match format {
                PixelFormat::Mono12Packed => {
                    out.push((p0 >> 4) as u8);
                    out.push(((p0 & 0xF) | ((p1 & 0xF) << 4)) as u8);
                    out.push((p1 >> 4) as u8);
                }
                PixelFormat::Mono12p => {
                    let bits = u32::from(p0) | (u32::from(p1) << 12);
                    out.extend_from_slice(&bits.to_le_bytes()[..3]);
                }
                _ => unreachable!(),
            }
        }
        out.truncate(format.frame_bytes(pixels.len() as u32, 1));
        out
    }

    #[test]
    fn codes_and_names_round_trip() {
        for f in ALL {
            assert_eq!(PixelFormat::from_code(f.code()), Ok(f));
            assert_eq!(PixelFormat::from_name(&f.name().to_lowercase()), Some(f));
        }
        assert_eq!(
            PixelFormat::from_code(0x0218_0014),
            Err(PixelError::Unknown { code: 0x0218_0014 })
        );
        assert_eq!(PixelFormat::from_name("BayerRG8"), None);
    }

    #[test]
    fn packed_12_bit_formats_unpack_every_value() {
        // All 4096 values, and an odd count so the last triple is half used.
        let pixels: Vec<u16> = (0..4096u16).chain([4095]).collect();
        for f in [PixelFormat::Mono12Packed, PixelFormat::Mono12p] {
            let bytes = pack12(f, &pixels);
            assert_eq!(bytes.len(), (3 * pixels.len()).div_ceil(2));
            let got = gray16(f.unpack(&bytes, pixels.len() as u32, 1).unwrap());
            assert_eq!(got, pixels, "{f}");
        }
        // The two layouts differ: the same bytes give other pixels.
        let a = pack12(PixelFormat::Mono12Packed, &[0x123, 0x456]);
        assert_eq!(a, [0x12, 0x63, 0x45]);
        let b = pack12(PixelFormat::Mono12p, &[0x123, 0x456]);
        assert_eq!(b, [0x23, 0x61, 0x45]);
    }

    #[test]
    fn unpacked_formats_keep_their_significant_bits() {
        let words = [0x0FFFu16, 0xF123, 0x03FF, 0xFFFF];
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let p = |f: PixelFormat| gray16(f.unpack(&bytes, 2, 2).unwrap());
        assert_eq!(p(PixelFormat::Mono16), words);
        assert_eq!(p(PixelFormat::Mono12), [0x0FFF, 0x0123, 0x03FF, 0x0FFF]);
        assert_eq!(p(PixelFormat::Mono10), [0x03FF, 0x0123, 0x03FF, 0x03FF]);
        assert_eq!(
            PixelFormat::Mono8.unpack(&[1, 2, 3, 4], 2, 2).unwrap(),
            Pixels::Gray8(vec![1, 2, 3, 4])
        );
    }

    #[test]
    fn a_short_buffer_is_an_error_not_a_panic() {
        let e = PixelFormat::Mono16.unpack(&[0; 7], 2, 2).unwrap_err();
        assert_eq!(
            e.to_string(),
            "Mono16 frame of 2 x 2 needs 8 bytes, the buffer holds 7"
        );
        assert!(PixelFormat::Mono12p.unpack(&[0; 5], 2, 2).is_err());
        assert!(PixelFormat::Mono8.unpack(&[], 0, 0).is_ok());
    }
}
