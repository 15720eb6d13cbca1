//! zfocus controller firmware for the NUCLEO-F446RE.
//!
//! This crate is only the board: it brings up clocks and peripherals, hands embedded-hal pins
//! and buses to [`zfocus_firmware::Controller`], and runs the superloop. Every motion, protocol
//! and safety decision lives in `zfocus-firmware`; see `README.md` here for the pin map.

#![no_std]
#![no_main]
#![deny(unsafe_code)]

mod clock;
#[cfg(not(feature = "qemu"))]
mod pins;
#[cfg(feature = "qemu")]
mod qemu;
#[cfg(not(feature = "qemu"))]
mod sensor;
mod uart;

use cortex_m_rt::entry;
use embedded_hal_bus::spi::ExclusiveDevice;
use panic_halt as _;
#[cfg(not(feature = "qemu"))]
use stm32f4xx_hal::{
    adc::{
        config::{AdcConfig, Clock as AdcClock, Resolution},
        Adc,
    },
    gpio::{Input, PA8, PA9, PB4, PB5, PC7},
};
use stm32f4xx_hal::{
    gpio::{Output, PinState, Speed, PB6},
    pac,
    prelude::*,
    rcc::Config as RccConfig,
    serial::{config::Config as SerialConfig, Serial},
    spi::{Mode, Phase, Polarity, Spi},
    timer::SysDelay,
};
use zfocus_firmware::{Controller, ControllerConfig, PiezoHw, StepperHw};

use crate::{clock::MicrosClock, uart::HostLink};
#[cfg(not(feature = "qemu"))]
use crate::{
    pins::{DirOutput, StepOutput},
    sensor::AdcPositionSensor,
};

/// The ST-LINK/V2-1 drives its 8 MHz MCO into OSC_IN (solder bridges SB16/SB50 as shipped on
/// MB1136 rev C and later), so the HSE runs in bypass mode with no crystal.
#[cfg(not(feature = "qemu"))]
const HSE_HZ: u32 = 8_000_000;
/// The F446's maximum; the HAL turns on voltage over-drive above 168 MHz and sets 5 flash wait
/// states. APB1 = 45 MHz (timers 90 MHz), APB2 = 90 MHz.
#[cfg(not(feature = "qemu"))]
const SYSCLK_HZ: u32 = 180_000_000;

/// Host link speed, bit/s.
const HOST_BAUD: u32 = 115_200;

/// Requested DAC SPI clock. The HAL picks the power-of-two divider of APB2 (90 MHz) for the
/// ratio 90/6 = 15, which is /16: SCLK = 5.625 MHz, under the 10 MHz this wiring is rated for.
/// (Asking for 10 MHz would give /8 = 11.25 MHz: the HAL rounds the divider down.)
const DAC_SPI_HZ: u32 = 6_000_000;
/// AD5791: SCLK idles low, data is latched on the falling (second) edge: CPOL = 0, CPHA = 1.
const DAC_SPI_MODE: Mode = Mode {
    polarity: Polarity::IdleLow,
    phase: Phase::CaptureOnSecondTransition,
};

/// Core cycles per microsecond.
#[cfg(not(feature = "qemu"))]
const CYCLES_PER_US: u32 = SYSCLK_HZ / 1_000_000;
/// Minimum STEP high and low time: 2 us covers DRV8825 (1.9 us), A4988 (1 us) and TMC22xx.
#[cfg(not(feature = "qemu"))]
const STEP_MIN_LEVEL_CYCLES: u32 = 2 * CYCLES_PER_US;
/// DIR setup time before a STEP edge: 1 us covers DRV8825 (650 ns) and A4988 (200 ns).
#[cfg(not(feature = "qemu"))]
const DIR_SETUP_CYCLES: u32 = CYCLES_PER_US;

/// Received bytes handed to the controller per pass. The USART holds one byte at a time, so a
/// pass rarely sees more than one; the cap only bounds the time spent reading.
const RX_CHUNK: usize = 16;

/// The DAC's `SpiDevice`: SPI1 with PB6 as its chip select (the AD5791's SYNC).
type DacSpi = ExclusiveDevice<Spi<pac::SPI1>, PB6<Output>, SysDelay>;
/// STEP on PA8, DIR on PA9, ENABLE on PC7; LIMIT_LOW on PB4 and LIMIT_HIGH on PB5.
#[cfg(not(feature = "qemu"))]
type RigController = Controller<
    DacSpi,
    AdcPositionSensor,
    StepOutput<PA8<Output>>,
    DirOutput<PA9<Output>>,
    PC7<Output>,
    PB4<Input>,
    PB5<Input>,
>;
/// Under QEMU: the DAC on SPI1 with its tap, and the plant's sensor, STEP, DIR, ENABLE and
/// switches inside the firmware (`qemu`).
#[cfg(feature = "qemu")]
type RigController = Controller<
    qemu::DacTap<DacSpi>,
    qemu::TapSensor,
    qemu::StepTap,
    qemu::DirTap,
    qemu::EnableTap,
    qemu::LimitTap,
    qemu::LimitTap,
>;

/// Why bring-up stopped. `halt` keeps it where a debugger can read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BootError {
    /// The device or core peripherals were already taken (bring-up ran twice).
    PeripheralsTaken,
    /// USART2 rejected the baud rate for the APB1 clock.
    SerialConfig,
    /// TIM2 rejected the free-running period.
    Timer,
}

/// Everything the superloop drives.
struct Board {
    clock: MicrosClock,
    link: HostLink,
    controller: RigController,
}

impl Board {
    /// Configures clocks and peripherals, and builds the controller at the present time.
    fn bring_up() -> Result<Board, BootError> {
        let dp = pac::Peripherals::take().ok_or(BootError::PeripheralsTaken)?;
        #[cfg_attr(feature = "qemu", allow(unused_mut))]
        let mut cp = cortex_m::Peripherals::take().ok_or(BootError::PeripheralsTaken)?;

        #[cfg(not(feature = "qemu"))]
        let mut rcc = dp.RCC.freeze(
            RccConfig::hse(HSE_HZ.Hz())
                .bypass_hse_oscillator()
                .sysclk(SYSCLK_HZ.Hz()),
        );
        // QEMU models no RCC: the HSI's 16 MHz everywhere, and nothing to wait for.
        #[cfg(feature = "qemu")]
        let mut rcc = dp.RCC.freeze(RccConfig::hsi());

        // The STEP guard times edges with the cycle counter (QEMU has none; its STEP is
        // counted in the firmware, with no driver to keep edges apart for).
        #[cfg(not(feature = "qemu"))]
        {
            cp.DCB.enable_trace();
            cp.DWT.enable_cycle_counter();
        }

        let gpioa = dp.GPIOA.split(&mut rcc);
        let gpiob = dp.GPIOB.split(&mut rcc);
        let gpioc = dp.GPIOC.split(&mut rcc);

        let mut clock = MicrosClock::start(dp.TIM2, &mut rcc).map_err(|_| BootError::Timer)?;

        let serial: Serial<pac::USART2> = dp
            .USART2
            .serial(
                (gpioa.pa2, gpioa.pa3),
                SerialConfig::default().baudrate(HOST_BAUD.bps()),
                &mut rcc,
            )
            .map_err(|_| BootError::SerialConfig)?;
        let link = HostLink::new(serial);

        // DAC on SPI1. Fast edges for a clean 5.6 MHz clock; CS starts high (deselected).
        let sck = gpioa.pa5.into_alternate().speed(Speed::VeryHigh);
        let miso = gpioa.pa6.into_alternate();
        let mosi = gpioa.pa7.into_alternate().speed(Speed::VeryHigh);
        let spi = Spi::new(
            dp.SPI1,
            (Some(sck), Some(miso), Some(mosi)),
            DAC_SPI_MODE,
            DAC_SPI_HZ.Hz(),
            &mut rcc,
        );
        let cs = gpiob.pb6.into_push_pull_output_in_state(PinState::High);
        let spi_delay = cp.SYST.delay(&rcc.clocks);
        let dac_spi: DacSpi = match ExclusiveDevice::new(spi, cs, spi_delay) {
            Ok(device) => device,
            // A GPIO write cannot fail on this HAL (the error type is `Infallible`).
            Err(never) => match never {},
        };

        #[cfg(not(feature = "qemu"))]
        let (piezo, stepper) = {
            // Position sensor on ADC1 / PA0. APB2 / 4 = 22.5 MHz; the ADC allows 36 MHz at most,
            // so the HAL's default APB2 / 2 = 45 MHz would be out of spec.
            let adc = Adc::new(
                dp.ADC1,
                true,
                AdcConfig::default()
                    .clock(AdcClock::Pclk2_div_4)
                    .resolution(Resolution::Twelve),
                &mut rcc,
            );
            let sensor = AdcPositionSensor::new(adc, gpioa.pa0.into_analog());

            // Stepper driver: outputs start low (driver disabled until `Controller::new`
            // enables it). Limit switches pull their input high when closed, so the pull-downs
            // make an unplugged switch read "not at the limit".
            let stepper = StepperHw {
                step: StepOutput::new(gpioa.pa8.into_push_pull_output(), STEP_MIN_LEVEL_CYCLES),
                dir: DirOutput::new(gpioa.pa9.into_push_pull_output(), DIR_SETUP_CYCLES),
                enable: gpioc.pc7.into_push_pull_output(),
                limit_low: gpiob.pb4.into_pull_down_input(),
                limit_high: gpiob.pb5.into_pull_down_input(),
            };
            (
                PiezoHw {
                    spi: dac_spi,
                    sensor,
                },
                stepper,
            )
        };
        // Under QEMU the plant is in the firmware (`qemu`): the DAC's codes are the
        // sensor's position, the STEP edges the manipulator's.
        #[cfg(feature = "qemu")]
        let (piezo, stepper) = {
            let _ = gpioc;
            (
                PiezoHw {
                    spi: qemu::DacTap::new(dac_spi),
                    sensor: qemu::TapSensor,
                },
                StepperHw {
                    step: qemu::StepTap::new(),
                    dir: qemu::DirTap,
                    enable: qemu::EnableTap,
                    limit_low: qemu::LimitTap::low(),
                    limit_high: qemu::LimitTap::high(),
                },
            )
        };

        let controller = Controller::new(
            ControllerConfig::default_rig(),
            piezo,
            Some(stepper),
            clock.now(),
        );
        Ok(Board {
            clock,
            link,
            controller,
        })
    }

    /// The superloop: receive, handle, poll, transmit, forever. Nothing in it waits on the
    /// UART; the longest steps are handling a complete request, a DAC write (about 5 us) and an
    /// ADC conversion (about 5.5 us).
    fn run(mut self) -> ! {
        let mut chunk: heapless::Vec<u8, RX_CHUNK> = heapless::Vec::new();
        loop {
            chunk.clear();
            self.link.receive(&mut chunk);
            if !chunk.is_empty() {
                self.controller.handle_bytes(&chunk, self.clock.now());
            }
            self.controller.poll(self.clock.now());
            let controller = &mut self.controller;
            self.link.transmit(|| controller.pop_outbound());
        }
    }
}

#[entry]
fn main() -> ! {
    match Board::bring_up() {
        Ok(board) => board.run(),
        Err(error) => halt(error),
    }
}

/// Parks the core after a failed bring-up, keeping `error` on the stack for a debugger
/// (`info locals` in gdb, or probe-rs' stack view).
fn halt(error: BootError) -> ! {
    let error = core::hint::black_box(error);
    loop {
        core::hint::black_box(&error);
        cortex_m::asm::wfi();
    }
}
