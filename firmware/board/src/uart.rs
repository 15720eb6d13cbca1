//! The host link on USART2, the ST-LINK's virtual COM port, serviced by polling.
//!
//! Owns USART2 and its pins, and one outbound frame in flight; it knows bytes and frames, not
//! messages. Nothing here waits: `receive` takes what the USART already holds and `transmit`
//! writes while the transmit register is empty, so a 128-byte reply (11 ms at 115200 baud) never
//! stalls step timing. The USART buffers a single received byte, so the main loop must come back
//! within one character time (87 us) to avoid an overrun; a lost byte breaks that frame's CRC,
//! which the controller counts, and the host retransmits.

use stm32f4xx_hal::{
    nb,
    pac::USART2,
    prelude::*,
    serial::{Rx, Serial, Tx},
};
use zfocus_protocol::WireFrame;

/// USART2's receive and transmit halves, plus the frame being sent.
pub struct HostLink {
    rx: Rx<USART2>,
    tx: Tx<USART2>,
    sending: WireFrame,
    sent: usize,
}

impl HostLink {
    /// Takes a configured USART2.
    pub fn new(serial: Serial<USART2>) -> Self {
        let (tx, rx) = serial.split();
        HostLink {
            rx,
            tx,
            sending: WireFrame::new(),
            sent: 0,
        }
    }

    /// Appends the bytes the USART holds now to `chunk`, without waiting, until `chunk` is full.
    ///
    /// A byte with a framing, noise, parity or overrun error is dropped (the HAL reads the data
    /// register to clear the error): the frame it belonged to then fails its CRC.
    pub fn receive<const N: usize>(&mut self, chunk: &mut heapless::Vec<u8, N>) {
        // At most N reads, so even a line that keeps erroring cannot hold the main loop.
        for _ in 0..N {
            if chunk.is_full() {
                return;
            }
            match self.rx.read() {
                Ok(byte) => {
                    // Cannot fail: `chunk` was not full.
                    let _ = chunk.push(byte);
                }
                Err(nb::Error::WouldBlock) => return,
                Err(nb::Error::Other(_line_error)) => {}
            }
        }
    }

    /// Writes queued frame bytes while the transmitter takes them without waiting; asks
    /// `next_frame` for another frame when the one in flight is done.
    pub fn transmit(&mut self, mut next_frame: impl FnMut() -> Option<WireFrame>) {
        loop {
            let Some(&byte) = self.sending.get(self.sent) else {
                match next_frame() {
                    Some(frame) => {
                        self.sending = frame;
                        self.sent = 0;
                        continue;
                    }
                    None => return,
                }
            };
            match self.tx.write(byte) {
                Ok(()) => self.sent += 1,
                // Transmit register full (or, never on this USART, an error): retry next pass.
                Err(_) => return,
            }
        }
    }
}
