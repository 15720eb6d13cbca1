//! The frame codec: postcard payload, CRC-32 appended little-endian, COBS, `0x00` terminator.
//!
//! [`encode`] writes one frame into a fixed buffer; [`FrameDecoder`] accumulates
//! bytes as they arrive, in chunks of any size, and yields one decoded message per
//! frame. Neither allocates nor panics, whatever the input.

use core::marker::PhantomData;

use crc::{Crc, CRC_32_ISO_HDLC};
use serde::{de::DeserializeOwned, Serialize};

/// Longest frame on the wire, bytes, including the `0x00` terminator.
pub const MAX_FRAME_LEN: usize = 128;

/// One encoded frame, terminator included.
pub type WireFrame = heapless::Vec<u8, MAX_FRAME_LEN>;

static CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// Bytes the CRC adds to a payload.
const CRC_LEN: usize = 4;

/// Why a message could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    /// The encoded frame would exceed [`MAX_FRAME_LEN`].
    TooLong,
}

impl core::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "message does not fit in a {MAX_FRAME_LEN}-byte frame")
    }
}

impl core::error::Error for EncodeError {}

/// Encodes `msg` as one frame: postcard, CRC-32 (LE) appended, COBS, `0x00` terminated.
pub fn encode<T: Serialize>(msg: &T) -> Result<WireFrame, EncodeError> {
    let storage = postcard::ser_flavors::Cobs::try_new(postcard::heapless_v0_9::ser::HVec::<
        MAX_FRAME_LEN,
    >::default())
    .map_err(|_| EncodeError::TooLong)?;
    let flavor = postcard::ser_flavors::crc::CrcModifier::new(storage, CRC32.digest());
    postcard::serialize_with_flavor(msg, flavor).map_err(|_| EncodeError::TooLong)
}

/// Why one received frame produced no message. Each kind is also counted in [`DecodeStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// The CRC did not match: the frame was corrupted on the way.
    Crc,
    /// The frame was longer than the decoder's buffer; it was dropped up to its terminator.
    Oversize,
    /// The COBS encoding was broken, or the frame was too short to hold a CRC.
    Malformed,
    /// The CRC matched but the payload is not a message of the expected type.
    Undecodable {
        /// The payload's leading varint `u16`, if it has one: a [`crate::Request`]'s `seq`,
        /// so the controller can still answer the sender.
        leading_u16: Option<u16>,
    },
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            DecodeError::Crc => f.write_str("frame CRC mismatch"),
            DecodeError::Oversize => f.write_str("frame longer than the receive buffer"),
            DecodeError::Malformed => f.write_str("malformed COBS frame"),
            DecodeError::Undecodable { .. } => f.write_str("frame payload did not decode"),
        }
    }
}

impl core::error::Error for DecodeError {}

/// Counters of a [`FrameDecoder`], since it was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecodeStats {
    /// Frames decoded into a message.
    pub frames: u32,
    /// Frames dropped for a CRC mismatch.
    pub crc_errors: u32,
    /// Frames dropped for exceeding the buffer.
    pub oversize: u32,
    /// Frames dropped for broken COBS or a missing CRC.
    pub malformed: u32,
    /// Frames with a good CRC whose payload did not decode.
    pub undecodable: u32,
}

/// Accumulates received bytes into frames and decodes them; `N` is the buffer size.
///
/// After garbage or an oversize frame it resynchronises at the next `0x00`.
/// Empty frames (consecutive `0x00`s, which senders may use to flush a line) are skipped.
#[derive(Debug, Clone)]
pub struct FrameDecoder<const N: usize> {
    buf: [u8; N],
    len: usize,
    /// Set when the present frame overflowed `buf`; it is dropped at its terminator.
    overflowed: bool,
    stats: DecodeStats,
}

impl<const N: usize> Default for FrameDecoder<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> FrameDecoder<N> {
    /// An empty decoder.
    pub const fn new() -> Self {
        FrameDecoder {
            buf: [0; N],
            len: 0,
            overflowed: false,
            stats: DecodeStats {
                frames: 0,
                crc_errors: 0,
                oversize: 0,
                malformed: 0,
                undecodable: 0,
            },
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    /// Drops any partial frame (for instance after the link was reopened).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Takes one byte; returns the outcome when the byte ends a non-empty frame.
    pub fn push<T: DeserializeOwned>(&mut self, byte: u8) -> Option<Result<T, DecodeError>> {
        if byte != 0 {
            if self.len < N {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
            return None;
        }
        let len = core::mem::replace(&mut self.len, 0);
        if core::mem::replace(&mut self.overflowed, false) {
            self.stats.oversize = self.stats.oversize.saturating_add(1);
            return Some(Err(DecodeError::Oversize));
        }
        if len == 0 {
            return None;
        }
        let outcome = self.decode_frame(len);
        let counter = match outcome {
            Ok(_) => &mut self.stats.frames,
            Err(DecodeError::Crc) => &mut self.stats.crc_errors,
            Err(DecodeError::Oversize) => &mut self.stats.oversize,
            Err(DecodeError::Malformed) => &mut self.stats.malformed,
            Err(DecodeError::Undecodable { .. }) => &mut self.stats.undecodable,
        };
        *counter = counter.saturating_add(1);
        Some(outcome)
    }

    fn decode_frame<T: DeserializeOwned>(&mut self, len: usize) -> Result<T, DecodeError> {
        let frame = &mut self.buf[..len];
        let n = cobs::decode_in_place(frame).map_err(|_| DecodeError::Malformed)?;
        // A payload is at least one byte (every message starts with a field or a tag).
        if n <= CRC_LEN {
            return Err(DecodeError::Malformed);
        }
        let decoded = &frame[..n];
        let (payload, crc) = decoded.split_at(n - CRC_LEN);
        let expected = CRC32.checksum(payload).to_le_bytes();
        if crc != expected {
            return Err(DecodeError::Crc);
        }
        match postcard::from_bytes::<T>(payload) {
            Ok(msg) => Ok(msg),
            Err(_) => Err(DecodeError::Undecodable {
                leading_u16: postcard::take_from_bytes::<u16>(payload)
                    .ok()
                    .map(|(v, _)| v),
            }),
        }
    }

    /// Feeds a chunk of bytes; the iterator yields one outcome per completed frame.
    ///
    /// Bytes the iterator has not reached when it is dropped are not consumed;
    /// drain it to feed the whole chunk.
    pub fn feed<'d, 'i, T: DeserializeOwned>(&'d mut self, bytes: &'i [u8]) -> Feed<'d, 'i, N, T> {
        Feed {
            decoder: self,
            input: bytes,
            _msg: PhantomData,
        }
    }
}

/// Iterator over the frames completed by one chunk; see [`FrameDecoder::feed`].
pub struct Feed<'d, 'i, const N: usize, T> {
    decoder: &'d mut FrameDecoder<N>,
    input: &'i [u8],
    _msg: PhantomData<fn() -> T>,
}

impl<const N: usize, T: DeserializeOwned> Iterator for Feed<'_, '_, N, T> {
    type Item = Result<T, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&byte, rest)) = self.input.split_first() {
            self.input = rest;
            if let Some(outcome) = self.decoder.push(byte) {
                return Some(outcome);
            }
        }
        None
    }
}
