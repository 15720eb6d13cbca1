//! Request/reply round trip over the pty against the simulated controller.
//!
//! Run: `cargo bench -p zfocus-tests --bench roundtrip`. Prints the median and p99 of
//! 10,000 requests of each kind (the simulated rig on its stepped clock answers at once,
//! so this is the host link + pty + decode + controller dispatch cost).

use std::time::Instant;

use zfocus::link::{Link, LinkConfig};
use zfocus_hil_sim::{SimConfig, SimRig};
use zfocus_protocol::Command;

const N: usize = 10_000;

fn main() {
    let rig = SimRig::spawn(SimConfig::stepped()).expect("rig starts");
    let mut link = Link::open_with(rig.port_path(), LinkConfig::default()).expect("link opens");
    for (name, cmd) in [
        ("Heartbeat", Command::Heartbeat),
        ("GetStatus", Command::GetStatus),
    ] {
        for _ in 0..200 {
            link.request(cmd).expect("warm-up");
        }
        let mut us: Vec<f64> = Vec::with_capacity(N);
        for _ in 0..N {
            let t = Instant::now();
            link.request(cmd).expect("request answered");
            us.push(t.elapsed().as_secs_f64() * 1e6);
        }
        us.sort_by(f64::total_cmp);
        let median = us[N / 2];
        let p99 = us[N * 99 / 100];
        println!("round trip {name:<9} over the pty: median {median:7.1} us, p99 {p99:7.1} us, max {:7.1} us (n = {N})", us[N - 1]);
    }
    let c = link.counters();
    println!("host counters: {c:?}");
}
