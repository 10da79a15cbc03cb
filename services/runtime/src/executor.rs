//! The one loop every gecko process runs: read the node's ports, call its
//! [`Node::update`], write its outputs; the PX4 `Run()` / ros2_control `read, update, write`
//! cycle.
//!
//! A node holds the decisions (watchdogs, failsafe, holds, restarts) and gets the time from
//! the executor, so it is unit-tested by stepping time. Its [`Ports`] hold the I/O (iceoryx2
//! topics, a MAVLink link) and nothing else. The executor owns the clock and the schedule:
//!
//! * **Real time** ([`Clocking::RealTime`]): one update per period, on absolute
//!   CLOCK_MONOTONIC deadlines (`clock_nanosleep`, not a WaitSet, whose timeouts round up to
//!   the millisecond). Between deadlines the ports are read every `poll_ns` when that is not
//!   0, so that arrival times are measured. A tick that overran by more than a period skips
//!   the deadlines it missed rather than burst.
//! * **Lockstep** ([`Clocking::Lockstep`]): the ports are read and the node updated in a
//!   tight loop; the node answers [`Step::Wait`] until the input it waits for has come (the
//!   state it answers, the command for its last state), so a run is deterministic.
//!
//! Before the first update the node's [`Node::start`] outputs are written (a plant's initial
//! state). The loop ends on SIGTERM/SIGINT ([`Ports::interrupted`]), on the node's [`Step::Last`], or
//! on an error. systemd is told READY once the loop starts, pinged from every update (when it
//! asked for a watchdog) and told STOPPING at the end.

use std::time::Duration;

use crate::notify::Notifier;

/// How the loop is clocked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocking {
    /// One update per period on absolute deadlines.
    RealTime,
    /// As fast as the node's inputs allow; the node waits for what it answers.
    Lockstep,
}

/// The schedule of one node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// Real time or lockstep.
    pub clocking: Clocking,
    /// The update period in real time \[ns\].
    pub period_ns: u64,
    /// Real time: read the inputs this often between updates \[ns\] (0: only at the update).
    pub poll_ns: u64,
    /// Lockstep: sleep this long when the node waits \[ns\].
    pub idle_ns: u64,
}

/// The time of one update.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tick {
    /// Now on CLOCK_MONOTONIC \[ns\].
    pub now_ns: u64,
    /// How late the update started after its deadline \[ns\] (0 in lockstep).
    pub lateness_ns: u64,
}

/// What an update decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step<O> {
    /// Nothing to do yet (lockstep: the awaited input has not come).
    Wait,
    /// Write these outputs; go on.
    Publish(O),
    /// Write these outputs and stop (the node's run is over).
    Last(O),
}

/// A process's decisions: one update per tick with the time injected.
pub trait Node {
    /// What the ports deliver between two updates.
    type Inputs;
    /// What one update asks the ports to send.
    type Outputs;
    /// Why the node stops with an error.
    type Error;
    /// One tick: consume `inputs` and decide.
    fn update(
        &mut self,
        tick: Tick,
        inputs: &mut Self::Inputs,
    ) -> Result<Step<Self::Outputs>, Self::Error>;
    /// The outputs sent once before the first update (a plant's initial state), if any;
    /// its clocks start at `now_ns`.
    fn start(&mut self, _now_ns: u64) -> Option<Self::Outputs> {
        None
    }
    /// The outputs sent when the loop ends (a last health sample), if any.
    fn finish(&mut self, now_ns: u64) -> Option<Self::Outputs>;
    /// How long the update that just published took, from reading its inputs \[ns\]: for a
    /// node that watches its compute budget. Called before its outputs are written.
    fn computed(&mut self, _compute_ns: u64) {}
}

/// A node's I/O: what it reads before an update and writes after.
pub trait Ports<N: Node> {
    /// Why a port failed.
    type Error: From<N::Error>;
    /// Takes what arrived into `inputs` (never blocks).
    fn read(&mut self, now_ns: u64, inputs: &mut N::Inputs) -> Result<(), Self::Error>;
    /// Sends an update's outputs (never blocks).
    fn write(&mut self, now_ns: u64, outputs: &N::Outputs) -> Result<(), Self::Error>;
    /// SIGTERM or SIGINT arrived.
    fn interrupted(&self) -> bool;
}

/// Test-only faults of the loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoopFaults {
    /// After this many updates (published or not) the loop hangs (sleeps for ever without
    /// updating or pinging the systemd watchdog), to test that a hung loop is noticed.
    pub hang_after_updates: Option<u64>,
}

/// How the loop ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ended {
    /// By SIGTERM/SIGINT, not by the node.
    pub interrupted: bool,
    /// Updates that published.
    pub updates: u64,
}

/// Runs `node` with `ports` on `schedule` until it ends. `clock` is CLOCK_MONOTONIC in a
/// process ([`crate::now_ns`]).
pub fn run<N: Node, P: Ports<N>>(
    node: &mut N,
    ports: &mut P,
    inputs: &mut N::Inputs,
    schedule: Schedule,
    faults: LoopFaults,
    clock: impl Fn() -> u64,
) -> Result<Ended, P::Error> {
    let mut notifier = Notifier::from_env();
    notifier.ready();
    let now = clock();
    let result = match node.start(now) {
        Some(first) => ports.write(now, &first),
        None => Ok(()),
    }
    .and_then(|()| run_loop(node, ports, inputs, schedule, faults, &clock, &mut notifier));
    notifier.stopping();
    let now = clock();
    if let Some(last) = node.finish(now) {
        // The loop is ending (perhaps on a port error): the last health is best effort.
        let _ = ports.write(now, &last);
    }
    result
}

fn run_loop<N: Node, P: Ports<N>>(
    node: &mut N,
    ports: &mut P,
    inputs: &mut N::Inputs,
    schedule: Schedule,
    faults: LoopFaults,
    clock: &impl Fn() -> u64,
    notifier: &mut Notifier,
) -> Result<Ended, P::Error> {
    let mut ended = Ended::default();
    let mut calls = 0u64;
    let period = schedule.period_ns.max(1);
    let mut deadline = clock() + period;
    loop {
        if ports.interrupted() {
            ended.interrupted = true;
            return Ok(ended);
        }
        let lateness_ns = match schedule.clocking {
            Clocking::RealTime => {
                let now = clock();
                if now < deadline {
                    let wake = if schedule.poll_ns > 0 {
                        deadline.min(now + schedule.poll_ns)
                    } else {
                        deadline
                    };
                    crate::rt::sleep_until_ns(wake);
                    if wake < deadline {
                        ports.read(clock(), inputs)?;
                        continue;
                    }
                }
                clock().saturating_sub(deadline)
            }
            Clocking::Lockstep => 0,
        };
        let started = clock();
        notifier.watchdog(started);
        if faults.hang_after_updates.is_some_and(|n| calls >= n) {
            tracing::error!(updates = calls, "test fault: the loop hangs");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        ports.read(started, inputs)?;
        // The tick's time is taken after the read, so that no input is stamped after it: a
        // process descheduled between a clock read and a port read would otherwise see a
        // fresh sample as stamped in the future.
        let now = clock();
        let tick = Tick {
            now_ns: now,
            lateness_ns,
        };
        let step = node.update(tick, inputs)?;
        calls += 1;
        match &step {
            Step::Wait => {
                if schedule.clocking == Clocking::Lockstep {
                    std::thread::sleep(Duration::from_nanos(schedule.idle_ns));
                }
            }
            Step::Publish(out) | Step::Last(out) => {
                node.computed(clock().saturating_sub(started));
                ports.write(now, out)?;
                ended.updates += 1;
            }
        }
        if matches!(step, Step::Last(_)) {
            return Ok(ended);
        }
        if schedule.clocking == Clocking::RealTime {
            deadline += period;
            let now = clock();
            if now > deadline + period {
                deadline += (now - deadline) / period * period;
            }
        }
    }
}

/// The samples that arrived between two updates, oldest first, without allocating: up to
/// `N` are kept; past that the oldest is dropped and counted. Latest-value topics deliver
/// one or two per period, so a full inbox means a peer that floods.
#[derive(Debug, Clone)]
pub struct Inbox<T: Copy + Default, const N: usize> {
    items: [T; N],
    len: usize,
    /// Samples dropped because the inbox was full.
    pub dropped: u64,
}

impl<T: Copy + Default, const N: usize> Default for Inbox<T, N> {
    fn default() -> Self {
        Inbox {
            items: [T::default(); N],
            len: 0,
            dropped: 0,
        }
    }
}

impl<T: Copy + Default, const N: usize> Inbox<T, N> {
    /// Keeps `item`, dropping the oldest when full.
    pub fn push(&mut self, item: T) {
        if N == 0 {
            self.dropped += 1;
            return;
        }
        if self.len == N {
            self.items.copy_within(1.., 0);
            self.len -= 1;
            self.dropped += 1;
        }
        self.items[self.len] = item;
        self.len += 1;
    }

    /// The kept samples, oldest first.
    pub fn as_slice(&self) -> &[T] {
        &self.items[..self.len]
    }

    /// Forgets the kept samples (the drop count stays).
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Number of kept samples.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No sample kept.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    #[test]
    fn the_inbox_keeps_the_newest_and_counts_what_it_drops() {
        let mut b: Inbox<u32, 3> = Inbox::default();
        for i in 1..=5 {
            b.push(i);
        }
        assert_eq!(b.as_slice(), &[3, 4, 5]);
        assert_eq!(b.dropped, 2);
        b.clear();
        assert!(b.is_empty());
        b.push(9);
        assert_eq!(b.as_slice(), &[9]);
    }

    /// Echoes each input once it has come; stops after `last`.
    struct Echo {
        last: u32,
    }

    impl Node for Echo {
        type Inputs = Option<u32>;
        type Outputs = u32;
        type Error = std::convert::Infallible;
        fn update(&mut self, _: Tick, inputs: &mut Option<u32>) -> Result<Step<u32>, Self::Error> {
            Ok(match inputs.take() {
                None => Step::Wait,
                Some(v) if v >= self.last => Step::Last(v),
                Some(v) => Step::Publish(v),
            })
        }
        fn finish(&mut self, _: u64) -> Option<u32> {
            Some(0)
        }
    }

    /// Delivers 1, 2, 3 ... on every other read; records what was written.
    struct Feed {
        reads: u32,
        written: Vec<u32>,
    }

    impl Ports<Echo> for Feed {
        type Error = std::convert::Infallible;
        fn read(&mut self, _: u64, inputs: &mut Option<u32>) -> Result<(), Self::Error> {
            self.reads += 1;
            if self.reads % 2 == 0 {
                *inputs = Some(self.reads / 2);
            }
            Ok(())
        }
        fn write(&mut self, _: u64, out: &u32) -> Result<(), Self::Error> {
            self.written.push(*out);
            Ok(())
        }
        fn interrupted(&self) -> bool {
            false
        }
    }

    /// Records the clock at each read; the node checks that its tick is not earlier.
    struct Check {
        read_at: std::rc::Rc<Cell<u64>>,
        ok: bool,
    }
    impl Node for Check {
        type Inputs = Option<u32>;
        type Outputs = u32;
        type Error = std::convert::Infallible;
        fn update(
            &mut self,
            tick: Tick,
            inputs: &mut Option<u32>,
        ) -> Result<Step<u32>, Self::Error> {
            self.ok &= tick.now_ns > self.read_at.get();
            Ok(match inputs.take() {
                Some(v) if v >= 5 => Step::Last(v),
                Some(v) => Step::Publish(v),
                None => Step::Wait,
            })
        }
        fn finish(&mut self, _: u64) -> Option<u32> {
            None
        }
    }

    struct Stamped {
        read_at: std::rc::Rc<Cell<u64>>,
        reads: u32,
    }

    impl Ports<Check> for Stamped {
        type Error = std::convert::Infallible;
        fn read(&mut self, now: u64, inputs: &mut Option<u32>) -> Result<(), Self::Error> {
            self.read_at.set(now);
            self.reads += 1;
            *inputs = Some(self.reads);
            Ok(())
        }
        fn write(&mut self, _: u64, _: &u32) -> Result<(), Self::Error> {
            Ok(())
        }
        fn interrupted(&self) -> bool {
            false
        }
    }

    #[test]
    fn the_tick_is_taken_after_the_inputs_are_read() {
        let t = Cell::new(0u64);
        let clock = || {
            t.set(t.get() + 10);
            t.get()
        };
        let read_at = std::rc::Rc::new(Cell::new(0));
        let mut ports = Stamped {
            read_at: read_at.clone(),
            reads: 0,
        };
        let mut node = Check { read_at, ok: true };
        let schedule = Schedule {
            clocking: Clocking::Lockstep,
            period_ns: 1,
            poll_ns: 0,
            idle_ns: 0,
        };
        let Ok(ended) = run(
            &mut node,
            &mut ports,
            &mut None,
            schedule,
            LoopFaults::default(),
            clock,
        );
        assert_eq!(ended.updates, 5);
        assert!(node.ok, "a tick was earlier than the read before it");
    }

    #[test]
    fn lockstep_waits_for_inputs_writes_each_answer_and_the_last_health() {
        let t = Cell::new(0u64);
        let clock = || {
            t.set(t.get() + 1);
            t.get()
        };
        let mut feed = Feed {
            reads: 0,
            written: Vec::new(),
        };
        let schedule = Schedule {
            clocking: Clocking::Lockstep,
            period_ns: 1_000_000,
            poll_ns: 0,
            idle_ns: 0,
        };
        let ended = run(
            &mut Echo { last: 3 },
            &mut feed,
            &mut None,
            schedule,
            LoopFaults::default(),
            clock,
        );
        let Ok(ended) = ended;
        assert_eq!(feed.written, vec![1, 2, 3, 0]);
        assert_eq!(ended.updates, 3);
        assert!(!ended.interrupted);
        assert_eq!(feed.reads, 6);
    }
}
