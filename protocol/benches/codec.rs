//! Encode + decode cost per frame, for the smallest and the largest messages.
//!
//! Run: `cargo bench -p zfocus-protocol --bench codec`.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use std::hint::black_box;
use zfocus_protocol::*;

fn status() -> ToHost {
    let axis = AxisStatus {
        position_nm: 12_500_000,
        target_nm: 12_500_000,
        speed_nm_per_s: 2_000_000,
        moving: false,
        homed: true,
        fault: None,
    };
    ToHost::Reply(Reply {
        seq: 4711,
        result: Ok(Answer::Status(Status {
            now_us: 3_600_000_000,
            axes: [Some(axis), Some(axis)],
            faults: FaultSet::EMPTY,
            link: LinkStats {
                frames_ok: 100_000,
                ..LinkStats::default()
            },
        })),
    })
}

fn bench(c: &mut Criterion) {
    let req = Request {
        seq: 4711,
        body: Command::MoveTo {
            axis: Axis::Piezo,
            position_nm: 50_000,
        },
    };
    let st = status();
    let req_frame = encode(&req).expect("fits");
    let st_frame = encode(&st).expect("fits");
    println!(
        "frame sizes: MoveTo request {} B, status reply {} B",
        req_frame.len(),
        st_frame.len()
    );

    c.bench_function("encode MoveTo request", |b| {
        b.iter(|| encode(black_box(&req)))
    });
    c.bench_function("decode MoveTo request", |b| {
        b.iter_batched_ref(
            FrameDecoder::<MAX_FRAME_LEN>::new,
            |dec| dec.feed::<Request>(black_box(&req_frame)).last(),
            BatchSize::SmallInput,
        )
    });
    c.bench_function("encode status reply", |b| b.iter(|| encode(black_box(&st))));
    c.bench_function("decode status reply", |b| {
        b.iter_batched_ref(
            FrameDecoder::<MAX_FRAME_LEN>::new,
            |dec| dec.feed::<ToHost>(black_box(&st_frame)).last(),
            BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
