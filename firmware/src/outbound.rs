//! The outbound queue: encoded frames waiting for the UART.
//!
//! Fixed capacity. When it is full, the oldest queued event makes room
//! (events are news the host can recover by asking for status); a reply is
//! only ever dropped if the queue holds nothing but replies, which a host that
//! waits for each answer never causes. Every drop is counted.

use heapless::Deque;
use zfocus_protocol::WireFrame;

/// Frames the controller can hold for the host.
pub(crate) const OUTBOUND_CAPACITY: usize = 8;

/// Whether a queued frame answers a request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Reply,
    Event,
}

/// A FIFO of encoded frames with the drop policy above.
#[derive(Debug, Default)]
pub(crate) struct Outbound {
    queue: Deque<(Kind, WireFrame), OUTBOUND_CAPACITY>,
    dropped: u32,
}

impl Outbound {
    /// Queues a reply, dropping the oldest event (else the oldest reply) if full.
    pub(crate) fn push_reply(&mut self, frame: WireFrame) {
        self.make_room(true);
        // make_room guarantees a free slot; if it did not, the frame is counted as dropped.
        if self.queue.push_back((Kind::Reply, frame)).is_err() {
            self.count_drop();
        }
    }

    /// Queues an event, dropping the oldest event if full (or this one if only replies are queued).
    pub(crate) fn push_event(&mut self, frame: WireFrame) {
        if !self.make_room(false) {
            self.count_drop();
            return;
        }
        if self.queue.push_back((Kind::Event, frame)).is_err() {
            self.count_drop();
        }
    }

    /// Takes the oldest frame.
    pub(crate) fn pop(&mut self) -> Option<WireFrame> {
        self.queue.pop_front().map(|(_, f)| f)
    }

    /// Frames dropped since boot.
    pub(crate) fn dropped(&self) -> u32 {
        self.dropped
    }

    /// Frames queued.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.queue.len()
    }

    fn count_drop(&mut self) {
        self.dropped = self.dropped.saturating_add(1);
    }

    /// Frees one slot if full. Returns whether a slot is free.
    fn make_room(&mut self, may_drop_reply: bool) -> bool {
        if !self.queue.is_full() {
            return true;
        }
        // Rotate the queue once, leaving out the first event; order is kept.
        let mut removed = false;
        for _ in 0..self.queue.len() {
            if let Some(item) = self.queue.pop_front() {
                if !removed && item.0 == Kind::Event {
                    removed = true;
                    continue;
                }
                // Cannot fail: one item was just popped.
                let _ = self.queue.push_back(item);
            }
        }
        if !removed && may_drop_reply {
            removed = self.queue.pop_front().is_some();
        }
        if removed {
            self.count_drop();
        }
        removed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(b: u8) -> WireFrame {
        WireFrame::from_slice(&[b, 0]).unwrap()
    }

    #[test]
    fn full_queue_drops_oldest_event_not_replies() {
        let mut q = Outbound::default();
        q.push_reply(f(1));
        q.push_event(f(2));
        q.push_event(f(3));
        for b in 4..=8 {
            q.push_reply(f(b));
        }
        assert_eq!(q.len(), 8);
        q.push_reply(f(9));
        assert_eq!(q.dropped(), 1);
        let order: Vec<u8> = core::iter::from_fn(|| q.pop()).map(|fr| fr[0]).collect();
        assert_eq!(order, vec![1, 3, 4, 5, 6, 7, 8, 9]);
    }

    #[test]
    fn event_into_a_queue_of_replies_is_dropped() {
        let mut q = Outbound::default();
        for b in 0..8 {
            q.push_reply(f(b));
        }
        q.push_event(f(100));
        assert_eq!(q.dropped(), 1);
        let order: Vec<u8> = core::iter::from_fn(|| q.pop()).map(|fr| fr[0]).collect();
        assert_eq!(order, (0..8).collect::<Vec<u8>>());
        // Last resort: a reply pushes out the oldest reply.
        for b in 0..8 {
            q.push_reply(f(b));
        }
        q.push_reply(f(8));
        assert_eq!(q.dropped(), 2);
        assert_eq!(q.pop().map(|fr| fr[0]), Some(1));
    }
}
