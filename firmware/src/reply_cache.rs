//! The reply cache: detects a retransmitted request and keeps its answer.
//!
//! A request is identified by its `seq` and the CRC-32 (ISO-HDLC, the frame
//! CRC) of its payload. The decoder hands over the decoded [`Request`], not its
//! bytes, so the payload is re-encoded with postcard to get them; postcard's
//! encoding of a value is canonical, so equal requests give equal payloads.
//! This module owns only that identity and the last encoded reply; it does
//! not execute anything.

use crc::{Crc, CRC_32_ISO_HDLC};
use zfocus_protocol::{Request, WireFrame, MAX_PAYLOAD_LEN};

static CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// What identifies one request on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct RequestKey {
    /// Sequence number.
    pub(crate) seq: u16,
    /// CRC-32 of the request's postcard payload.
    pub(crate) payload_crc: u32,
}

impl RequestKey {
    /// The key of `request`, or `None` if it does not encode (then it is never treated as a retransmission).
    pub(crate) fn of(request: &Request) -> Option<Self> {
        let mut buf = [0u8; MAX_PAYLOAD_LEN];
        let payload = postcard::to_slice(request, &mut buf).ok()?;
        Some(RequestKey {
            seq: request.seq,
            payload_crc: CRC32.checksum(payload),
        })
    }
}

/// The last executed request and the frame that answered it.
#[derive(Clone, Debug, Default)]
pub(crate) struct ReplyCache {
    last: Option<(RequestKey, WireFrame)>,
}

impl ReplyCache {
    /// The cached reply if `key` is the last executed request.
    pub(crate) fn lookup(&self, key: RequestKey) -> Option<&WireFrame> {
        match &self.last {
            Some((k, frame)) if *k == key => Some(frame),
            _ => None,
        }
    }

    /// Remembers `reply` as the answer to `key`, replacing the previous one.
    pub(crate) fn store(&mut self, key: RequestKey, reply: WireFrame) {
        self.last = Some((key, reply));
    }

    /// Forgets the last request (a new session started).
    pub(crate) fn clear(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zfocus_protocol::{Axis, Command};

    fn req(seq: u16, position_nm: i32) -> Request {
        Request {
            seq,
            body: Command::MoveTo {
                axis: Axis::Piezo,
                position_nm,
            },
        }
    }

    #[test]
    fn same_seq_and_payload_hits_other_misses() {
        let mut cache = ReplyCache::default();
        let k1 = RequestKey::of(&req(7, 100)).unwrap();
        let frame = WireFrame::from_slice(&[1, 2, 3, 0]).unwrap();
        cache.store(k1, frame.clone());
        assert_eq!(
            cache.lookup(RequestKey::of(&req(7, 100)).unwrap()),
            Some(&frame)
        );
        // Same seq, other payload: a new request (e.g. the host restarted its counter).
        assert_eq!(cache.lookup(RequestKey::of(&req(7, 101)).unwrap()), None);
        assert_eq!(cache.lookup(RequestKey::of(&req(8, 100)).unwrap()), None);
        cache.clear();
        assert_eq!(cache.lookup(k1), None);
    }

    #[test]
    fn key_crc_is_the_frame_crc_of_the_payload() {
        let r = req(300, -5);
        let key = RequestKey::of(&r).unwrap();
        let frame = zfocus_protocol::encode(&r).unwrap();
        // Undo COBS by hand: the last 4 decoded bytes are the CRC the host sent.
        let mut decoded = [0u8; 128];
        let n = cobs_decode(&frame[..frame.len() - 1], &mut decoded);
        let crc = u32::from_le_bytes(decoded[n - 4..n].try_into().unwrap());
        assert_eq!(key.payload_crc, crc);
        assert_eq!(key.seq, 300);
    }

    /// Minimal COBS decoder for the test above.
    fn cobs_decode(src: &[u8], dst: &mut [u8]) -> usize {
        let (mut i, mut o) = (0, 0);
        while i < src.len() {
            let code = src[i] as usize;
            i += 1;
            for _ in 1..code {
                dst[o] = src[i];
                o += 1;
                i += 1;
            }
            if code < 0xFF && i < src.len() {
                dst[o] = 0;
                o += 1;
            }
        }
        o
    }
}
