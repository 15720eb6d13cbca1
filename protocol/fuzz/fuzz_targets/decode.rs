//! Decodes arbitrary bytes as both directions' messages; whatever decodes must
//! re-encode and decode to itself, and the counters must account for every frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use zfocus_protocol::{encode, FrameDecoder, Request, ToHost, MAX_FRAME_LEN};

fn check<T>(data: &[u8])
where
    T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let mut dec = FrameDecoder::<MAX_FRAME_LEN>::new();
    let mut seen = 0u32;
    for msg in dec.feed::<T>(data) {
        seen += 1;
        if let Ok(msg) = msg {
            let frame = encode(&msg).expect("a decoded message fits in a frame");
            let mut again = FrameDecoder::<MAX_FRAME_LEN>::new();
            let back: Vec<_> = again.feed::<T>(&frame).collect();
            assert_eq!(back.len(), 1);
            let back = back[0].as_ref().expect("a re-encoded message decodes");
            // Compared as frames, not values: a measurement or tuning carrying a NaN `f32` is
            // not equal to itself, but must still decode and re-encode to the same bytes.
            assert_eq!(encode(back).expect("fits"), frame);
        }
    }
    let s = dec.stats();
    assert_eq!(
        seen,
        s.frames + s.crc_errors + s.oversize + s.malformed + s.undecodable
    );
}

fuzz_target!(|data: &[u8]| {
    check::<Request>(data);
    check::<ToHost>(data);
});
