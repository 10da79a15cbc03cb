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
//! * **State-triggered** ([`Clocking::Triggered`]): the node is updated as soon as
//!   [`Node::triggered`] says that what arrived is to be answered (the controller: a new
//!   state), and otherwise once a period after its last update, the watchdog update (the
//!   controller's failsafe when the state is late).
//! * **Lockstep** ([`Clocking::Lockstep`]): the ports are read and the node updated in a
//!   tight loop; the node answers [`Step::Wait`] until the input it waits for has come (the
//!   state it answers, the command for its last state), so a run is deterministic.
//!
//! How a real-time loop waits: it sleeps until the next deadline, waking every `poll_ns` to
//! read the ports; around the time the node expects its next input ([`Node::expected_ns`],
//! for a periodic input a [`Cadence`]), from `spin_ns` before it until `spin_ns` after it, or
//! `spin_late_ns` after it while it has not come, it reads them without sleeping, yielding
//! the CPU between reads to a peer that is runnable on it. A sleep on this kind of machine
//! ends tens of microseconds late, a read of an iceoryx2 port takes a fraction of one: the
//! spin buys the latency with the CPU of that window, and only while an input is awaited.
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
    /// An update as soon as the node's trigger has come, or a period after the last update.
    Triggered,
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
    /// Real time: read the inputs without sleeping from this long before the node's expected
    /// input until this long after it \[ns\] (0: never spin).
    pub spin_ns: u64,
    /// Real time: when the expected input is late, go on spinning until this long after the
    /// time it was expected \[ns\] (at least `spin_ns`): a late input costs CPU only while it
    /// is late, and is not left to the next poll and a sleep that ends late.
    pub spin_late_ns: u64,
    /// Lockstep: sleep this long when the node waits \[ns\].
    pub idle_ns: u64,
}

/// The time of one update.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tick {
    /// Now on CLOCK_MONOTONIC \[ns\].
    pub now_ns: u64,
    /// How late the update started after its deadline \[ns\] (0 in lockstep, and for a
    /// triggered update).
    pub lateness_ns: u64,
    /// State-triggered: the update answers the node's trigger (false: the watchdog update).
    pub triggered: bool,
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
    /// State-triggered: whether what arrived in `inputs` is to be answered now.
    fn triggered(&self, _inputs: &Self::Inputs) -> bool {
        false
    }
    /// Real time: when the node expects its next input \[ns\] (`None`: it awaits none, or
    /// it is in `inputs` already), so that the loop spins for it instead of sleeping.
    fn expected_ns(&self, _inputs: &Self::Inputs) -> Option<u64> {
        None
    }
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
    /// Sleeps until `deadline_ns`, or less when an input may have arrived: then it returns
    /// true. By default it sleeps to the deadline; ports with a file descriptor to wait on
    /// (a socket) block on it, so that a datagram wakes the loop at once instead of at its
    /// next poll.
    fn wait_until(&mut self, deadline_ns: u64) -> bool {
        crate::rt::sleep_until_ns(deadline_ns);
        false
    }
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
    // A spin does not ask for signals: `interrupted` costs a system call, and the window is
    // bounded, so a signal is seen right after it.
    let mut spun = false;
    loop {
        if !spun && ports.interrupted() {
            ended.interrupted = true;
            return Ok(ended);
        }
        spun = false;
        let (lateness_ns, triggered) = match schedule.clocking {
            Clocking::RealTime => {
                let now = clock();
                if now < deadline {
                    let expected = node.expected_ns(inputs);
                    match pause(now, deadline, expected, &schedule, |t| ports.wait_until(t)) {
                        Pause::Spin => {
                            spun = true;
                            ports.read(clock(), inputs)?;
                            continue;
                        }
                        Pause::Woken => {
                            ports.read(clock(), inputs)?;
                            continue;
                        }
                        Pause::Slept { woke_at } if woke_at < deadline => {
                            ports.read(clock(), inputs)?;
                            continue;
                        }
                        Pause::Slept { .. } => {}
                    }
                }
                (clock().saturating_sub(deadline), false)
            }
            Clocking::Triggered => {
                let now = clock();
                if now < deadline {
                    ports.read(now, inputs)?;
                    if node.triggered(inputs) {
                        (0, true)
                    } else {
                        let expected = node.expected_ns(inputs);
                        spun = pause(now, deadline, expected, &schedule, |t| ports.wait_until(t))
                            == Pause::Spin;
                        continue;
                    }
                } else {
                    (now - deadline, false)
                }
            }
            Clocking::Lockstep => (0, false),
        };
        let started = clock();
        notifier.watchdog(started);
        if faults.hang_after_updates.is_some_and(|n| calls >= n) {
            tracing::error!(updates = calls, "test fault: the loop hangs");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        // A triggered update's inputs were read just now, to see the trigger.
        if !triggered {
            ports.read(started, inputs)?;
        }
        // The tick's time is taken after the read, so that no input is stamped after it: a
        // process descheduled between a clock read and a port read would otherwise see a
        // fresh sample as stamped in the future.
        let now = clock();
        let tick = Tick {
            now_ns: now,
            lateness_ns,
            triggered,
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
        match schedule.clocking {
            Clocking::RealTime => {
                deadline += period;
                let now = clock();
                if now > deadline + period {
                    deadline += (now - deadline) / period * period;
                }
            }
            // The watchdog: a period after the last update, triggered or not.
            Clocking::Triggered => deadline = now + period,
            Clocking::Lockstep => {}
        }
    }
}

/// How a real-time loop waited for its next read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pause {
    /// Not at all: inside the spin window around the expected input.
    Spin,
    /// It slept until `woke_at` (the deadline, the next poll, or the spin window's start).
    Slept { woke_at: u64 },
    /// It was woken before that: an input may have arrived.
    Woken,
}

/// The wait before the next read at `now`: none inside the spin window around `expected`,
/// otherwise a sleep until the first of the deadline, the next poll and the window's start.
fn pause(
    now: u64,
    deadline: u64,
    expected: Option<u64>,
    s: &Schedule,
    wait_until: impl FnOnce(u64) -> bool,
) -> Pause {
    let mut wake = deadline;
    if s.poll_ns > 0 {
        wake = wake.min(now.saturating_add(s.poll_ns));
    }
    if let Some(e) = expected.filter(|_| s.spin_ns > 0) {
        let late = s.spin_ns.max(s.spin_late_ns);
        let (from, to) = (e.saturating_sub(s.spin_ns), e.saturating_add(late));
        if (from..to).contains(&now) {
            // Give the CPU to a peer that is runnable on it (the process whose input this
            // waits for, on a machine with fewer cores than spinning processes); the
            // scheduler returns at once when none is.
            std::thread::yield_now();
            return Pause::Spin;
        }
        if from > now {
            wake = wake.min(from);
        }
    }
    if wait_until(wake) {
        Pause::Woken
    } else {
        Pause::Slept { woke_at: wake }
    }
}

/// When a periodic input is next due, for [`Node::expected_ns`]: each of the last `N`
/// arrivals projected forward by whole periods, the earliest projection wins. The sender runs
/// on absolute deadlines, so its on-time arrivals set the schedule and a late one does not
/// shift it (the next input after a late one comes on time, and an expectation of "a period
/// after the last arrival" would open the spin window after it had come).
#[derive(Debug, Clone)]
pub struct Cadence<const N: usize> {
    period_ns: u64,
    arrivals: [u64; N],
    len: usize,
    next: usize,
}

impl<const N: usize> Cadence<N> {
    /// No arrival yet, inputs every `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Cadence {
            period_ns: period_ns.max(1),
            arrivals: [0; N],
            len: 0,
            next: 0,
        }
    }

    /// An input arrived at `at_ns`.
    pub fn arrived(&mut self, at_ns: u64) {
        if N == 0 {
            return;
        }
        self.arrivals[self.next] = at_ns;
        self.next = (self.next + 1) % N;
        self.len = (self.len + 1).min(N);
    }

    /// When the next input is due, after the newest arrival (`None` before the first).
    pub fn expected_ns(&self) -> Option<u64> {
        if self.len == 0 {
            return None;
        }
        let p = self.period_ns;
        let newest = self.arrivals[(self.next + N - 1) % N];
        let start = (self.next + N - self.len) % N;
        (0..self.len)
            .map(|i| self.arrivals[(start + i) % N])
            .filter(|&a| a <= newest)
            .map(|a| {
                // Whole periods from a to the newest arrival (rounded: the newest may be late
                // or early by less than half a period), then one more.
                let k = (newest - a + p / 2) / p + 1;
                a.saturating_add(k * p)
            })
            .min()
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
            spin_ns: 0,
            spin_late_ns: 0,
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
            spin_ns: 0,
            spin_late_ns: 0,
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

    /// Answers each input as it comes (tick.triggered), and its watchdog updates too.
    struct Answer {
        ticks: Vec<Tick>,
    }

    impl Node for Answer {
        type Inputs = Option<u32>;
        type Outputs = u32;
        type Error = std::convert::Infallible;
        fn update(
            &mut self,
            tick: Tick,
            inputs: &mut Option<u32>,
        ) -> Result<Step<u32>, Self::Error> {
            self.ticks.push(tick);
            let v = inputs.take().unwrap_or(0);
            Ok(if self.ticks.len() >= 6 {
                Step::Last(v)
            } else {
                Step::Publish(v)
            })
        }
        fn finish(&mut self, _: u64) -> Option<u32> {
            None
        }
        fn triggered(&self, inputs: &Option<u32>) -> bool {
            inputs.is_some()
        }
    }

    /// Delivers 1, 2, 3 on reads 5, 10 and 15, then nothing.
    struct Sparse {
        reads: u32,
    }

    impl Ports<Answer> for Sparse {
        type Error = std::convert::Infallible;
        fn read(&mut self, _: u64, inputs: &mut Option<u32>) -> Result<(), Self::Error> {
            self.reads += 1;
            if self.reads % 5 == 0 && self.reads <= 15 {
                *inputs = Some(self.reads / 5);
            }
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
    fn state_triggered_answers_each_input_at_once_and_a_period_of_silence_with_the_watchdog() {
        // The clock moves 10 ns per reading; the watchdog period is 1000 ns.
        let t = Cell::new(0u64);
        let clock = || {
            t.set(t.get() + 10);
            t.get()
        };
        let mut node = Answer { ticks: Vec::new() };
        let schedule = Schedule {
            clocking: Clocking::Triggered,
            period_ns: 1000,
            poll_ns: 0,
            spin_ns: 0,
            spin_late_ns: 0,
            idle_ns: 0,
        };
        let Ok(ended) = run(
            &mut node,
            &mut Sparse { reads: 0 },
            &mut None,
            schedule,
            LoopFaults::default(),
            clock,
        );
        assert_eq!(ended.updates, 6);
        let triggered: Vec<bool> = node.ticks.iter().map(|k| k.triggered).collect();
        // Three inputs, answered as they came; then silence: watchdog updates, one period
        // after the last update each.
        assert_eq!(triggered, [true, true, true, false, false, false]);
        assert!(node.ticks[..3].iter().all(|k| k.lateness_ns == 0));
        for w in node.ticks.windows(2).skip(2) {
            let gap = w[1].now_ns - w[0].now_ns;
            assert!((1000..1100).contains(&gap), "watchdog gap {gap} ns");
        }
    }

    /// After a late input the next is expected on the sender's schedule, not a period after
    /// the late one; on time throughout, a period after the newest; a lost input (a gap of
    /// two periods) keeps the schedule.
    #[test]
    fn the_cadence_keeps_the_senders_schedule_through_late_and_lost_inputs() {
        const P: u64 = 1_000_000;
        let mut c = Cadence::<8>::new(P);
        assert_eq!(c.expected_ns(), None);
        for k in 0..5 {
            c.arrived(10 * P + k * P + 3_000);
        }
        assert_eq!(c.expected_ns(), Some(15 * P + 3_000));
        // The sixth comes 180 us late: the seventh is still due on time.
        c.arrived(15 * P + 183_000);
        assert_eq!(c.expected_ns(), Some(16 * P + 3_000));
        // The seventh is lost; the eighth comes on time.
        c.arrived(17 * P + 3_000);
        assert_eq!(c.expected_ns(), Some(18 * P + 3_000));
        // Once every on-time arrival has left the window, the late ones set it.
        for k in 0..8 {
            c.arrived(18 * P + k * P + 150_000);
        }
        assert_eq!(c.expected_ns(), Some(26 * P + 150_000));
    }

    #[test]
    fn the_loop_spins_only_inside_the_window_around_the_expected_input() {
        let s = Schedule {
            clocking: Clocking::RealTime,
            period_ns: 1_000_000,
            poll_ns: 50_000,
            spin_ns: 100,
            spin_late_ns: 0,
            idle_ns: 0,
        };
        // The wait is the ports': here it records until when it was asked to wait.
        let pause =
            |now, deadline, expected, s: &Schedule| pause(now, deadline, expected, s, |_| false);
        assert_eq!(pause(1_000, 10_000, Some(1_050), &s), Pause::Spin);
        assert_eq!(pause(1_000, 10_000, Some(1_099), &s), Pause::Spin);
        assert_eq!(
            pause(1_000, 10_000, Some(900), &s),
            Pause::Slept { woke_at: 10_000 }
        );
        // Before the window: a sleep until it opens (or the poll, or the deadline).
        assert_eq!(
            pause(1_000, 10_000, Some(5_000), &s),
            Pause::Slept { woke_at: 4_900 }
        );
        assert_eq!(
            pause(1_000, 3_000, Some(5_000), &s),
            Pause::Slept { woke_at: 3_000 }
        );
        assert_eq!(
            pause(1_000, 90_000, None, &s),
            Pause::Slept { woke_at: 51_000 }
        );
        // A late input: spinning goes on to spin_late_ns after the expected time.
        let late = Schedule {
            spin_late_ns: 400,
            ..s
        };
        assert_eq!(pause(1_000, 10_000, Some(700), &late), Pause::Spin);
        assert_eq!(
            pause(1_000, 10_000, Some(500), &late),
            Pause::Slept { woke_at: 10_000 }
        );
        assert_eq!(pause(1_000, 10_000, Some(1_099), &late), Pause::Spin);
        let no_spin = Schedule { spin_ns: 0, ..late };
        assert_eq!(
            pause(1_000, 10_000, Some(1_050), &no_spin),
            Pause::Slept { woke_at: 10_000 }
        );
        // Ports that were woken by an input say so, and the loop reads at once.
        let mut asked = 0;
        let woken = super::pause(1_000, 10_000, Some(5_000), &s, |t| {
            asked = t;
            true
        });
        assert_eq!((woken, asked), (Pause::Woken, 4_900));
    }
}
