//! Putting a hardware camera's frames on the controller's clock, so that the measurement
//! sent to the controller carries the exposure's time (the controller's latency
//! correction, paper 1's delay-compensated update, depends on it).
//!
//! Two offsets, each estimated from pairs of readings of two clocks:
//! - camera -> host: every frame carries the camera's timestamp and the host's time of
//!   its arrival. The arrival is later than the timestamp by the transfer time, which is
//!   never negative and often near its floor, so the offset is the *smallest*
//!   `arrival - timestamp` over a window of recent frames (the minimum-delay estimate
//!   of network clock synchronisation; the window follows the clocks' drift).
//!   A camera whose clock already is the host's (synchronised by PTP, IEEE 1588, as
//!   GigE Vision 2 cameras can be, or a camera on this machine) is recognised by its
//!   first frame: stamped within [`SYNCHRONISED_WITHIN_NS`] of its arrival on the host's
//!   epoch clock. Its stamps are then taken as they are: the estimate above would put
//!   every exposure late by the least transfer time, which it cannot tell from an offset.
//! - host -> controller: a status request answered with the controller's clock; the
//!   reading lies between sending and receiving, so it is placed at the midpoint, and the
//!   exchange with the shortest round trip in a window is kept (its error is at most
//!   half that round trip).

use std::collections::VecDeque;

/// A first frame stamped within this of its arrival (ns, on the Unix epoch) marks a
/// camera synchronised with the host's clock; a free-running camera counts from its
/// power-up, decades from the epoch.
pub const SYNCHRONISED_WITHIN_NS: u64 = 1_000_000_000;
/// Frames over which the camera -> host offset is the minimum.
pub const CAMERA_WINDOW: usize = 256;
/// Status exchanges over which the host -> controller offset is kept.
pub const CONTROLLER_WINDOW: usize = 32;
/// How often a long run renews the host -> controller offset, ns: two crystals drift
/// apart by up to ~100 ppm (0.1 ms a second, 6 ms a minute), so an offset measured once
/// at the start is stale within seconds. Each renewal is [`RESYNC_EXCHANGES`] exchanges,
/// so the window spans the last 8 s.
pub const RESYNC_EVERY_NS: u64 = 1_000_000_000;
/// Status exchanges per renewal.
pub const RESYNC_EXCHANGES: usize = 4;

/// Of the last `window` `(value, key)` pairs, the value of the least key.
#[derive(Debug, Clone)]
struct WindowMin {
    window: usize,
    values: VecDeque<(i128, i128)>,
}

impl WindowMin {
    fn new(window: usize) -> WindowMin {
        WindowMin {
            window: window.max(1),
            values: VecDeque::new(),
        }
    }

    /// Adds `(value, key)` and returns the value of the least key in the window.
    fn push(&mut self, value: i128, key: i128) -> i128 {
        if self.values.len() == self.window {
            self.values.pop_front();
        }
        self.values.push_back((value, key));
        self.values
            .iter()
            .min_by_key(|(_, k)| *k)
            .map_or(value, |(v, _)| *v)
    }

    /// The least key in the window.
    fn least_key(&self) -> Option<i128> {
        self.values.iter().map(|(_, k)| *k).min()
    }
}

/// The camera's clock on the host's, from frame timestamps and arrival times.
#[derive(Debug, Clone)]
pub struct CameraToHost {
    delays: WindowMin,
    offset_ns: Option<i128>,
    synchronised: Option<bool>,
}

impl Default for CameraToHost {
    fn default() -> Self {
        CameraToHost::new(CAMERA_WINDOW)
    }
}

impl CameraToHost {
    /// An estimate over the last `window` frames.
    pub fn new(window: usize) -> CameraToHost {
        CameraToHost {
            delays: WindowMin::new(window),
            offset_ns: None,
            synchronised: None,
        }
    }

    /// Takes a frame stamped `camera_ns` by the camera that arrived at `host_ns`, and
    /// returns its exposure time on the host's clock, ns.
    pub fn observe(&mut self, camera_ns: u64, host_ns: u64) -> u64 {
        // The least delay is the least `arrival - stamp`.
        let d = i128::from(host_ns) - i128::from(camera_ns);
        let synchronised = *self
            .synchronised
            .get_or_insert(d.unsigned_abs() < u128::from(SYNCHRONISED_WITHIN_NS));
        if synchronised {
            self.offset_ns = Some(0);
            return camera_ns;
        }
        self.offset_ns = Some(self.delays.push(d, d));
        self.to_host_ns(camera_ns).unwrap_or(host_ns)
    }

    /// Whether the camera's clock was found to be the host's (`None` before a frame).
    pub fn synchronised(&self) -> Option<bool> {
        self.synchronised
    }

    /// `camera_ns` on the host's clock, once a frame was observed.
    pub fn to_host_ns(&self, camera_ns: u64) -> Option<u64> {
        let t = i128::from(camera_ns) + self.offset_ns?;
        u64::try_from(t).ok()
    }
}

/// The controller's clock on the host's, from status exchanges.
#[derive(Debug, Clone)]
pub struct HostToController {
    exchanges: WindowMin,
    offset_ns: Option<i128>,
    last_ns: Option<u64>,
}

impl Default for HostToController {
    fn default() -> Self {
        HostToController::new(CONTROLLER_WINDOW)
    }
}

impl HostToController {
    /// An estimate over the last `window` exchanges.
    pub fn new(window: usize) -> HostToController {
        HostToController {
            exchanges: WindowMin::new(window),
            offset_ns: None,
            last_ns: None,
        }
    }

    /// Takes one exchange: a request sent at `sent_ns` (host), answered with the
    /// controller's `controller_us`, received at `received_ns` (host).
    pub fn observe(&mut self, sent_ns: u64, controller_us: u64, received_ns: u64) {
        let round_trip = received_ns.saturating_sub(sent_ns);
        let mid = i128::from(sent_ns) + i128::from(round_trip / 2);
        let offset = i128::from(controller_us) * 1000 - mid;
        self.offset_ns = Some(self.exchanges.push(offset, i128::from(round_trip)));
        self.last_ns = Some(received_ns);
    }

    /// Whether the offset is due for renewal at host time `now_ns`
    /// ([`RESYNC_EVERY_NS`] after the last exchange, or never measured).
    pub fn due(&self, now_ns: u64) -> bool {
        self.last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= RESYNC_EVERY_NS)
    }

    /// `host_ns` on the controller's clock, us, once an exchange was observed.
    pub fn to_controller_us(&self, host_ns: u64) -> Option<u64> {
        let t = i128::from(host_ns) + self.offset_ns?;
        u64::try_from(t.div_euclid(1000)).ok()
    }

    /// The round trip of the exchange the offset comes from, ns: twice the largest error.
    pub fn uncertainty_ns(&self) -> Option<u64> {
        self.exchanges
            .least_key()
            .and_then(|k| u64::try_from(k).ok())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64 as Rng;

    /// A controller whose crystal runs 100 ppm fast, exchanges of 60-160 us round trip:
    /// an offset measured once at the start is 60 ms off ten minutes later; renewed every
    /// second ([`RESYNC_EVERY_NS`], [`RESYNC_EXCHANGES`] at a time) it stays within the
    /// round trip plus the window's 8 s of drift (0.8 ms).
    #[test]
    fn renewing_the_controller_offset_follows_a_drifting_crystal() {
        let controller_us =
            |host_ns: u64| (host_ns as f64 * (1.0 + 100e-6) / 1000.0) as u64 + 5_000_000;
        let mut rng = Rng::new(11);
        let mut exchange = |map: &mut HostToController, at_ns: u64| {
            let rt = 60_000 + (rng.next_f64() * 100_000.0) as u64;
            let read_at = at_ns + (rng.next_f64() * rt as f64) as u64;
            map.observe(at_ns, controller_us(read_at), at_ns + rt);
        };
        let start_ns = 1_000_000_000;
        let (mut once, mut renewed) = (HostToController::default(), HostToController::default());
        for k in 0..32u64 {
            exchange(&mut once, start_ns + k * 200_000);
            exchange(&mut renewed, start_ns + k * 200_000);
        }
        let mut worst_us = 0.0f64;
        let mut renewals = 0;
        for ms in (0..600_000u64).step_by(10) {
            let now = start_ns + 10_000_000 + ms * 1_000_000;
            if renewed.due(now) {
                renewals += 1;
                for j in 0..RESYNC_EXCHANGES as u64 {
                    exchange(&mut renewed, now + j * 200_000);
                }
            }
            let truth = controller_us(now) as f64;
            let err = renewed.to_controller_us(now).unwrap() as f64 - truth;
            worst_us = worst_us.max(err.abs());
        }
        let end = start_ns + 610_000_000_000;
        let stale_us = once.to_controller_us(end).unwrap() as f64 - controller_us(end) as f64;
        assert!(stale_us.abs() > 55_000.0, "once: {stale_us} us");
        assert!(worst_us < 1_000.0, "renewed: worst {worst_us} us");
        // Once a second, give or take the 10 ms steps of this check and the burst itself.
        assert!(
            (590..=600).contains(&renewals),
            "{renewals} renewals in 600 s"
        );
    }

    /// A camera clock 3.2 s behind the host's, transfer delays of 2 ms plus up to 6 ms
    /// of jitter: after a few frames the mapped time is within the floor's jitter of the
    /// true exposure, never later than it by the full delay.
    #[test]
    fn camera_offsets_follow_the_least_delay() {
        let mut rng = Rng::new(7);
        let mut map = CameraToHost::new(64);
        let skew_ns = 3_200_000_000i64;
        let mut worst_after_warmup = 0i64;
        for i in 0..1000u64 {
            let exposure_host = 10_000_000_000 + i * 10_000_000;
            let camera_ns = (exposure_host as i64 - skew_ns) as u64;
            let delay = 2_000_000 + (rng.next_f64() * 6_000_000.0) as u64;
            let mapped = map.observe(camera_ns, exposure_host + delay);
            let err = mapped as i64 - exposure_host as i64;
            assert!(err >= 0, "mapped before the exposure by {err} ns");
            if i >= 64 {
                worst_after_warmup = worst_after_warmup.max(err);
            }
        }
        // The floor is 2 ms; the least of 64 uniform jitters is ~0.1 ms above it.
        assert!(
            (2_000_000..2_600_000).contains(&worst_after_warmup),
            "{worst_after_warmup} ns"
        );
    }

    /// A camera stamping on the host's own clock (PTP, or this machine) is taken as it
    /// is: no least-delay shift, which would put each exposure late by the transfer.
    #[test]
    fn a_synchronised_camera_keeps_its_stamps() {
        let mut map = CameraToHost::new(8);
        let epoch_ns = 1_798_000_000_000_000_000u64;
        assert_eq!(map.observe(epoch_ns, epoch_ns + 4_000_000), epoch_ns);
        assert_eq!(map.synchronised(), Some(true));
        assert_eq!(
            map.observe(epoch_ns + 10_000_000, epoch_ns + 13_000_000),
            epoch_ns + 10_000_000
        );
        // A free-running counter (seconds since power-up) is estimated instead.
        let mut free = CameraToHost::new(8);
        free.observe(5_000_000_000, epoch_ns);
        assert_eq!(free.synchronised(), Some(false));
    }

    /// A camera whose clock runs ahead of the host's (a negative offset) maps as well.
    #[test]
    fn a_camera_clock_ahead_of_the_host_maps_back() {
        let mut map = CameraToHost::new(8);
        for i in 0..8u64 {
            let host = 1_000_000 + i * 1000;
            let got = map.observe(host + 5_000_000_000, host + 100);
            assert!(got <= host + 100);
        }
        assert_eq!(map.to_host_ns(5_001_000_000), Some(1_000_100));
    }

    /// The exchange with the shortest round trip sets the offset: its midpoint error is
    /// at most half of it, whatever the others were.
    #[test]
    fn the_controller_offset_comes_from_the_shortest_exchange() {
        let mut map = HostToController::new(8);
        assert_eq!(map.to_controller_us(1), None);
        // Controller clock = host clock - 1 s, in us. Exchanges with asymmetric delays.
        let truth = |host_ns: u64| (host_ns - 1_000_000_000) / 1000;
        let exchanges = [(40_000u64, 5_000u64), (30_000, 29_000), (3_000, 1_000)];
        let mut t = 2_000_000_000u64;
        for (up, down) in exchanges {
            let controller_us = truth(t + up);
            map.observe(t, controller_us, t + up + down);
            t += 10_000_000;
        }
        assert_eq!(map.uncertainty_ns(), Some(4_000));
        let got = map.to_controller_us(5_000_000_000).unwrap();
        let want = truth(5_000_000_000);
        assert!(got.abs_diff(want) <= 2, "{got} vs {want}");
    }
}
