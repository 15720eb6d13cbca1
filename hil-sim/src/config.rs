//! What a simulated rig is made of: [`SimConfig`] and the boot state.
//!
//! Plain data plus validation; it must not start anything.

use zfocus_firmware::ControllerConfig;

use crate::clock::ClockMode;
use crate::error::SimError;
use crate::faults::LinkFaults;
use crate::plant::PlantConfig;

/// The state the rig is in when its port is handed out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BootState {
    /// Power-up: the manipulator is unhomed, wherever the plant's `stepper.start_nm` put it.
    Fresh,
    /// The simulator homes the manipulator and parks it at the middle of its soft limits
    /// (12.5 mm on the default rig), in simulated time, before the port is handed out.
    #[default]
    HomedAtMid,
}

/// Everything a simulated rig is made of.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// Seeds every random source (sensor noise, link faults): same seed, same run.
    pub seed: u64,
    /// Real time, or a virtual clock moved by [`crate::SimRig::advance`].
    pub clock: ClockMode,
    /// Faults injected on each direction of the serial link.
    pub link_faults: LinkFaults,
    /// The controller firmware's configuration.
    pub controller: ControllerConfig,
    /// The physical rig.
    pub plant: PlantConfig,
    /// State when the port is handed out.
    pub boot: BootState,
    /// How long the rig thread keeps looking at its ports, without sleeping, before it
    /// waits in `poll` for the next byte. Zero (the default) never spins. A spinning
    /// thread answers a request without the wake-up of a sleeping one (with the host
    /// spinning too, more than half of a pty round trip on a virtual machine), at the cost of a busy core for this long after
    /// every wake-up of the rig thread (each byte, each call of the handle, and on the
    /// real-time clock at least every 20 ms: an idle `zfocus-sim serve` with 1 ms spins
    /// about 5-8 % of a core): for latency benchmarks and for a rig with a core to spare.
    pub busy_poll: std::time::Duration,
}

impl Default for SimConfig {
    /// Seed 1, real time, a perfect link, the default rig, homed at mid-travel. The
    /// simulated rig's piezo rides on the manipulator's z (a coarse/fine focus drive), so
    /// its controller boots with the focus lock's offload on
    /// ([`zfocus_firmware::COARSE_FINE_OFFLOAD_BAND_NM`]).
    fn default() -> Self {
        let mut controller = ControllerConfig::default_rig();
        controller.lock.offload_band_nm = zfocus_firmware::COARSE_FINE_OFFLOAD_BAND_NM;
        SimConfig {
            seed: 1,
            clock: ClockMode::RealTime,
            link_faults: LinkFaults::NONE,
            controller,
            plant: PlantConfig::default_rig(),
            boot: BootState::HomedAtMid,
            busy_poll: std::time::Duration::ZERO,
        }
    }
}

impl SimConfig {
    /// The default rig on the stepped clock, for tests.
    pub fn stepped() -> Self {
        SimConfig {
            clock: ClockMode::Stepped,
            ..SimConfig::default()
        }
    }

    /// Checks the link rates and the plant parameters.
    pub fn validate(&self) -> Result<(), SimError> {
        self.link_faults.validate()?;
        self.plant.validate()
    }

    /// Seed of one random source, derived from [`SimConfig::seed`] so that the
    /// sources are independent of each other.
    pub(crate) fn seed_for(&self, source: SeedSource) -> u64 {
        splitmix64(self.seed ^ splitmix64(source as u64 + 1))
    }
}

/// The random sources of a rig.
#[derive(Debug, Clone, Copy)]
pub(crate) enum SeedSource {
    /// Piezo sensor noise.
    Sensor = 1,
    /// Host -> controller link faults.
    ToController = 2,
    /// Controller -> host link faults.
    ToHost = 3,
}

/// The SplitMix64 finaliser: spreads nearby seeds far apart.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::FaultRates;

    #[test]
    fn sources_get_distinct_reproducible_seeds() {
        let c = SimConfig::default();
        let s = [
            c.seed_for(SeedSource::Sensor),
            c.seed_for(SeedSource::ToController),
            c.seed_for(SeedSource::ToHost),
        ];
        assert_ne!(s[0], s[1]);
        assert_ne!(s[1], s[2]);
        assert_eq!(s[0], SimConfig::default().seed_for(SeedSource::Sensor));
        let other = SimConfig {
            seed: 2,
            ..SimConfig::default()
        };
        assert_ne!(other.seed_for(SeedSource::Sensor), s[0]);
    }

    #[test]
    fn validation_covers_link_and_plant() {
        assert!(SimConfig::default().validate().is_ok());
        let mut c = SimConfig::stepped();
        assert_eq!(c.clock, ClockMode::Stepped);
        c.link_faults.to_controller = FaultRates {
            drop: -0.5,
            ..FaultRates::NONE
        };
        assert!(matches!(
            c.validate(),
            Err(SimError::InvalidRate {
                direction: "to_controller",
                rate: "drop",
                ..
            })
        ));
    }
}
