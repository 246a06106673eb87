//! Where the three processes of `anpid run` run and how they wait — the *layout* — and the one
//! rule that says which layouts cannot work, which ones hurt, and which skipped ticks the
//! kernel's RT throttle explains.
//!
//! Everything here is a pure function of a [`Layout`] (and of what the caller read from the
//! machine), so `anpid run`, the hand-started processes and `anpid tune` apply the same rule.
//!
//! The rule: a process that busy-waits (`spin`, or `yield`, which under `SCHED_FIFO` hands the
//! CPU only to `SCHED_FIFO` threads of its own priority) in `SCHED_FIFO` never lets a process
//! of lower priority on its CPU run, nor one of equal priority when it spins (`SCHED_FIFO` has
//! no time slices). When that process is the one it waits for, the wait can only end by its
//! time limit: every cycle misses. The plant waits for the controller's torque
//! (`loop.plant_wait`), the controller for the plant's state (`loop.controller_wait`); nothing
//! waits for the logger, which is starved instead. The plant's hybrid tick wait
//! (`loop.spin_us`) sleeps first, so it leaves the CPU to the others and is never refused.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::config::{Config, WaitStrategy};

/// One of the three processes of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Plant,
    Controller,
    Logger,
}

impl Role {
    pub const ALL: [Role; 3] = [Role::Plant, Role::Controller, Role::Logger];

    pub fn name(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Controller => "controller",
            Role::Logger => "logger",
        }
    }

    /// The configuration key of its wait for its peer, if it has one that can busy-wait.
    pub fn wait_key(self) -> Option<&'static str> {
        match self {
            Role::Plant => Some("loop.plant_wait"),
            Role::Controller => Some("loop.controller_wait"),
            Role::Logger => None,
        }
    }

    /// The process it waits for in every cycle: the plant for the controller's torque, the
    /// controller for the plant's state.
    pub fn waits_for(self) -> Option<Role> {
        match self {
            Role::Plant => Some(Role::Controller),
            Role::Controller => Some(Role::Plant),
            Role::Logger => None,
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Where one process runs and how it waits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Placement {
    /// The CPU it is pinned to; `None`: the kernel places it.
    pub cpu: Option<usize>,
    /// Its `SCHED_FIFO` priority; `None`: `SCHED_OTHER`.
    pub fifo_priority: Option<i32>,
    /// How it waits for its peer; `None` for the logger (it polls and sleeps).
    pub wait: Option<WaitStrategy>,
}

impl Placement {
    /// It busy-waits under `SCHED_FIFO`: it keeps its CPU from every thread it outranks.
    pub fn busy_waits(&self) -> bool {
        self.fifo_priority.is_some()
            && matches!(self.wait, Some(WaitStrategy::Spin | WaitStrategy::Yield))
    }

    /// Its priority as the scheduler ranks it: `SCHED_OTHER` below every FIFO priority.
    fn rank(&self) -> i32 {
        self.fifo_priority.unwrap_or(0)
    }

    /// It keeps `other` (on the same CPU) from running while it busy-waits.
    fn starves(&self, other: &Placement) -> bool {
        self.busy_waits()
            && match self.wait {
                // sched_yield under SCHED_FIFO lets FIFO threads of the same priority run.
                Some(WaitStrategy::Yield) => other.rank() < self.rank(),
                _ => other.rank() <= self.rank(),
            }
    }

    fn describe(&self) -> String {
        match self.fifo_priority {
            Some(priority) => format!("SCHED_FIFO {priority}"),
            None => "SCHED_OTHER".to_owned(),
        }
    }
}

/// The resolved layout of a run: each process's placement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    pub plant: Placement,
    /// `None`: a foreign controller (`run.controller_cmd`), or the end of the link to a
    /// controller on another host (`run.remote`, whose placement is that host's
    /// `[rt.controller]`): its placement is its own.
    pub controller: Option<Placement>,
    pub logger: Placement,
}

impl Layout {
    /// The layout `config` asks for.
    pub fn of(config: &Config) -> Self {
        let placement = |rt: &crate::config::rt_settings::RtSettings, wait| Placement {
            cpu: rt.cpu,
            fifo_priority: rt.fifo_priority,
            wait,
        };
        Self {
            plant: placement(&config.rt.plant, Some(config.loop_.plant_wait)),
            controller: (config.run.controller_cmd.is_none() && config.run.remote.is_none())
                .then(|| placement(&config.rt.controller, Some(config.loop_.controller_wait))),
            logger: placement(&config.rt.logger, None),
        }
    }

    pub fn get(&self, role: Role) -> Option<&Placement> {
        match role {
            Role::Plant => Some(&self.plant),
            Role::Controller => self.controller.as_ref(),
            Role::Logger => Some(&self.logger),
        }
    }

    /// The first reason this layout cannot make progress (plant first), if any.
    pub fn refusal(&self) -> Option<LayoutRefusal> {
        for waiter_role in [Role::Plant, Role::Controller] {
            let (Some(waiter), Some(peer_role)) = (self.get(waiter_role), waiter_role.waits_for())
            else {
                continue;
            };
            let Some(peer) = self.get(peer_role) else {
                continue;
            };
            if let (Some(cpu), Some(peer_cpu)) = (waiter.cpu, peer.cpu)
                && cpu == peer_cpu
                && waiter.starves(peer)
            {
                return Some(LayoutRefusal {
                    waiter: waiter_role,
                    peer: peer_role,
                    cpu,
                    waiter_placement: *waiter,
                    peer_placement: *peer,
                });
            }
        }
        None
    }

    /// The busy-waiting processes pinned to `cpu` that outrank `placement` there.
    fn starving(&self, role: Role) -> Vec<Role> {
        let Some(victim) = self.get(role) else {
            return Vec::new();
        };
        let Some(cpu) = victim.cpu else {
            return Vec::new();
        };
        Role::ALL
            .into_iter()
            .filter(|&other| other != role)
            .filter(|&other| {
                self.get(other)
                    .is_some_and(|p| p.cpu == Some(cpu) && p.starves(victim))
            })
            .collect()
    }

    /// What hurts in a layout that works: a logger on a busy-waiter's CPU, busy-waiters on
    /// every CPU of `cpus` (the CPUs the run may use). One sentence each.
    pub fn warnings(&self, cpus: &[usize]) -> Vec<String> {
        let mut warnings = Vec::new();
        for starver in self.starving(Role::Logger) {
            let (cpu, placement) = match self.get(starver) {
                Some(p) => (p.cpu.unwrap_or_default(), p),
                None => continue,
            };
            warnings.push(format!(
                "the logger shares CPU {cpu} with the {starver}, which busy-waits there \
                 ({} = \"{}\", {}): the logger gets that CPU only while the {starver} sleeps \
                 or the kernel's RT throttle takes it back, and loses records at high rates \
                 (move rt.logger.cpu)",
                starver.wait_key().unwrap_or("its wait"),
                wait_name(placement.wait),
                placement.describe()
            ));
        }
        let spinners: Vec<(Role, Option<usize>)> = Role::ALL
            .into_iter()
            .filter_map(|role| {
                self.get(role)
                    .filter(|p| p.busy_waits())
                    .map(|p| (role, p.cpu))
            })
            .collect();
        let mut occupied: Vec<usize> = spinners.iter().filter_map(|(_, cpu)| *cpu).collect();
        occupied.sort_unstable();
        occupied.dedup();
        let unpinned = spinners.iter().filter(|(_, cpu)| cpu.is_none()).count();
        let free = cpus.iter().filter(|cpu| !occupied.contains(cpu)).count();
        if !spinners.is_empty() && !cpus.is_empty() && free <= unpinned {
            let who: Vec<String> = spinners
                .iter()
                .map(|(role, cpu)| match cpu {
                    Some(cpu) => format!("the {role} on CPU {cpu}"),
                    None => format!("the {role} (unpinned)"),
                })
                .collect();
            warnings.push(format!(
                "the busy-waiting processes ({}) leave none of the {} CPUs {cpus:?} free: the \
                 logger, the launcher and the kernel's own work run only when the RT throttle \
                 takes a CPU back",
                who.join(", "),
                cpus.len()
            ));
        }
        warnings
    }

    /// A `SCHED_FIFO` process busy-waits on the plant's CPU: the plant's CPU goes to other
    /// work only when the kernel throttles real-time tasks, so a stall of the plant there is
    /// the throttle's.
    pub fn busy_wait_on_plant_cpu(&self) -> bool {
        self.plant.busy_waits()
            || self.plant.cpu.is_some_and(|cpu| {
                self.controller
                    .is_some_and(|c| c.cpu == Some(cpu) && c.busy_waits())
            })
    }
}

fn wait_name(wait: Option<WaitStrategy>) -> &'static str {
    wait.map_or("none", WaitStrategy::name)
}

/// Why a layout cannot make progress: `waiter` busy-waits on `cpu` for `peer`, which it never
/// lets run there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub struct LayoutRefusal {
    pub waiter: Role,
    pub peer: Role,
    pub cpu: usize,
    pub waiter_placement: Placement,
    pub peer_placement: Placement,
}

impl LayoutRefusal {
    /// The configuration keys that make the layout: the waiter's wait, both CPUs, both
    /// priorities.
    pub fn keys(&self) -> [String; 5] {
        [
            self.waiter.wait_key().unwrap_or_default().to_owned(),
            format!("rt.{}.cpu", self.waiter),
            format!("rt.{}.cpu", self.peer),
            format!("rt.{}.fifo_priority", self.waiter),
            format!("rt.{}.fifo_priority", self.peer),
        ]
    }
}

impl fmt::Display for LayoutRefusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [
            wait_key,
            waiter_cpu,
            peer_cpu,
            waiter_priority,
            peer_priority,
        ] = self.keys();
        let wait = wait_name(self.waiter_placement.wait);
        write!(
            f,
            "{wait_key} = \"{wait}\" cannot work with the {waiter} ({}) and the {peer} ({}) both \
             on CPU {cpu} ({waiter_cpu} = {peer_cpu} = {cpu}): the {waiter} would busy-wait for \
             the {peer} without ever letting it run, so every cycle would miss; put {peer_cpu} \
             on another CPU, raise {peer_priority} above {waiter_priority}, or set {wait_key} = \
             \"event\"",
            self.waiter_placement.describe(),
            self.peer_placement.describe(),
            waiter = self.waiter,
            peer = self.peer,
            cpu = self.cpu,
        )
    }
}

/// The kernel's real-time throttle: `SCHED_FIFO` tasks of a CPU may run `runtime_us` of every
/// `period_us` (`/proc/sys/kernel/sched_rt_runtime_us`, `sched_rt_period_us`); the rest goes to
/// other tasks when they wait. `runtime_us` −1 means no throttle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RtThrottle {
    pub runtime_us: i64,
    pub period_us: u64,
}

impl RtThrottle {
    /// The longest time per period that the throttle can take from a busy-waiting FIFO task, in
    /// ns; `None` when it takes none.
    pub fn gap_ns(&self) -> Option<u64> {
        let runtime = u64::try_from(self.runtime_us).ok()?;
        (runtime < self.period_us).then(|| (self.period_us - runtime) * 1000)
    }
}

/// A stall of the plant: the wake-up of `cycle` came `late_ns` after its tick, and the
/// `skipped_ticks` grid ticks it passed were dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stall {
    pub cycle: u64,
    pub late_ns: u64,
    pub skipped_ticks: u64,
}

/// The skipped ticks the RT throttle explains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThrottleAttribution {
    /// Stalls that coincide with the throttle.
    pub stalls: u64,
    /// Their skipped ticks.
    pub skipped_ticks: u64,
    /// The throttle's gap, the longest stall it can cause (ms).
    pub gap_ms: f64,
}

/// Slack on the gap for the wake-up after it (the timer floor is far below a millisecond).
const THROTTLE_SLACK_NS: u64 = 1_000_000;

/// The stalls that coincide with the RT throttle: with a `SCHED_FIFO` busy-wait on the plant's
/// CPU and an active throttle, every stall no longer than the throttle's gap (plus 1 ms for the
/// wake-up). `None` when the throttle cannot explain any (no busy-wait there, no throttle, or
/// no stall).
pub fn attribute_to_throttle(
    layout: &Layout,
    throttle: Option<RtThrottle>,
    stalls: &[Stall],
) -> Option<ThrottleAttribution> {
    let gap = throttle?.gap_ns()?;
    if !layout.busy_wait_on_plant_cpu() {
        return None;
    }
    let coinciding = stalls
        .iter()
        .filter(|stall| stall.late_ns <= gap + THROTTLE_SLACK_NS);
    let (count, ticks) = coinciding.fold((0, 0), |(n, t), s| (n + 1, t + s.skipped_ticks));
    (count > 0).then_some(ThrottleAttribution {
        stalls: count,
        skipped_ticks: ticks,
        gap_ms: gap as f64 / 1e6,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const WAITS: [WaitStrategy; 3] = [WaitStrategy::Spin, WaitStrategy::Yield, WaitStrategy::Event];
    const CPUS: [Option<usize>; 3] = [None, Some(0), Some(1)];
    const PRIORITIES: [Option<i32>; 4] = [None, Some(1), Some(79), Some(80)];

    fn rank(p: Option<i32>) -> i32 {
        p.unwrap_or(0)
    }

    /// The rule spelled out case by case, independently of the implementation.
    fn expected_stuck(waiter: &Placement, peer: &Placement) -> bool {
        let same_cpu = waiter.cpu.is_some() && waiter.cpu == peer.cpu;
        let fifo = waiter.fifo_priority.is_some();
        let outranks = match waiter.wait {
            Some(WaitStrategy::Spin) => rank(peer.fifo_priority) <= rank(waiter.fifo_priority),
            Some(WaitStrategy::Yield) => rank(peer.fifo_priority) < rank(waiter.fifo_priority),
            _ => false,
        };
        same_cpu && fifo && outranks
    }

    fn placements(wait: bool) -> Vec<Placement> {
        let waits: Vec<Option<WaitStrategy>> = if wait {
            WAITS.iter().copied().map(Some).collect()
        } else {
            vec![None]
        };
        let mut all = Vec::new();
        for cpu in CPUS {
            for fifo_priority in PRIORITIES {
                for &wait in &waits {
                    all.push(Placement {
                        cpu,
                        fifo_priority,
                        wait,
                    });
                }
            }
        }
        all
    }

    #[test]
    fn every_plant_controller_combination_is_refused_exactly_when_a_busy_wait_starves_its_peer() {
        let logger = Placement {
            cpu: Some(1),
            fifo_priority: None,
            wait: None,
        };
        let mut refused = 0;
        let mut cases = 0;
        for plant in placements(true) {
            for controller in placements(true) {
                cases += 1;
                let layout = Layout {
                    plant,
                    controller: Some(controller),
                    logger,
                };
                let plant_stuck = expected_stuck(&plant, &controller);
                let controller_stuck = expected_stuck(&controller, &plant);
                let refusal = layout.refusal();
                assert_eq!(
                    refusal.is_some(),
                    plant_stuck || controller_stuck,
                    "{layout:?}"
                );
                if let Some(refusal) = refusal {
                    refused += 1;
                    // The plant's wait is named first when both are stuck.
                    let waiter = if plant_stuck {
                        Role::Plant
                    } else {
                        Role::Controller
                    };
                    assert_eq!(refusal.waiter, waiter, "{layout:?}");
                    assert_eq!(refusal.peer, waiter.waits_for().unwrap());
                    assert_eq!(Some(refusal.cpu), plant.cpu);
                    let sentence = refusal.to_string();
                    for key in refusal.keys() {
                        assert!(sentence.contains(&key), "{key} not in {sentence}");
                    }
                    assert!(!sentence.contains('\n'));
                }
                // A foreign controller's placement is unknown: nothing is refused.
                let foreign = Layout {
                    controller: None,
                    ..layout
                };
                assert_eq!(foreign.refusal(), None);
            }
        }
        assert_eq!(cases, 36 * 36);
        assert!(refused > 0 && refused < cases);
    }

    #[test]
    fn the_issue_s_layouts() {
        let fifo = |cpu, priority, wait| Placement {
            cpu: Some(cpu),
            fifo_priority: Some(priority),
            wait: Some(wait),
        };
        let logger = Placement {
            cpu: Some(1),
            fifo_priority: None,
            wait: None,
        };
        // The default's processes with spin/spin or yield/yield on CPU 0: refused, the plant's
        // wait named.
        for wait in [WaitStrategy::Spin, WaitStrategy::Yield] {
            let layout = Layout {
                plant: fifo(0, 80, wait),
                controller: Some(fifo(0, 79, wait)),
                logger,
            };
            let refusal = layout.refusal().expect("refused");
            assert_eq!(refusal.waiter, Role::Plant);
            assert!(
                refusal
                    .to_string()
                    .starts_with("loop.plant_wait = \"spin\"")
                    || refusal
                        .to_string()
                        .starts_with("loop.plant_wait = \"yield\"")
            );
        }
        // A spinning controller below an event-waiting plant on the same CPU works: the plant
        // preempts it; but a logger there would starve.
        let layout = Layout {
            plant: fifo(0, 80, WaitStrategy::Event),
            controller: Some(fifo(0, 79, WaitStrategy::Spin)),
            logger: Placement {
                cpu: Some(0),
                ..logger
            },
        };
        assert_eq!(layout.refusal(), None);
        let warnings = layout.warnings(&[0, 1]);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("logger shares CPU 0 with the controller"));
        // Spinners on both CPUs of a 2-CPU machine, the logger on CPU 0.
        let layout = Layout {
            plant: fifo(0, 80, WaitStrategy::Spin),
            controller: Some(fifo(1, 79, WaitStrategy::Spin)),
            logger: Placement {
                cpu: Some(0),
                ..logger
            },
        };
        assert_eq!(layout.refusal(), None);
        let warnings = layout.warnings(&[0, 1]);
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(warnings[0].contains("logger shares CPU 0 with the plant"));
        assert!(warnings[1].contains("leave none of the 2 CPUs"));
        // On a 4-CPU machine two CPUs stay free.
        assert_eq!(layout.warnings(&[0, 1, 2, 3]).len(), 1);
        // The default layout: nothing to say.
        let default = Layout::of(&Config::load(None, &[]).expect("the built-in default.toml"));
        assert_eq!(default.refusal(), None);
        assert!(default.warnings(&[0, 1]).is_empty());
        assert!(!default.busy_wait_on_plant_cpu());
    }

    #[test]
    fn logger_starvation_and_free_cpus_exhaustively() {
        for plant in placements(true) {
            for controller in placements(true) {
                for logger in placements(false) {
                    let layout = Layout {
                        plant,
                        controller: Some(controller),
                        logger,
                    };
                    let warnings = layout.warnings(&[0, 1]);
                    let starving = [plant, controller]
                        .iter()
                        .filter(|p| expected_stuck(p, &logger))
                        .count();
                    let logger_warnings = warnings
                        .iter()
                        .filter(|w| w.starts_with("the logger shares"))
                        .count();
                    assert_eq!(logger_warnings, starving, "{layout:?}: {warnings:?}");
                    let spinners: Vec<&Placement> = [&plant, &controller]
                        .into_iter()
                        .filter(|p| p.busy_waits())
                        .collect();
                    let pinned: std::collections::BTreeSet<usize> =
                        spinners.iter().filter_map(|p| p.cpu).collect();
                    let unpinned = spinners.iter().filter(|p| p.cpu.is_none()).count();
                    let no_cpu_free = !spinners.is_empty() && 2 - pinned.len() <= unpinned;
                    assert_eq!(
                        warnings.iter().any(|w| w.contains("leave none of the")),
                        no_cpu_free,
                        "{layout:?}: {warnings:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_throttle_explains_stalls_only_with_a_busy_wait_on_the_plant_s_cpu() {
        let throttle = RtThrottle {
            runtime_us: 950_000,
            period_us: 1_000_000,
        };
        assert_eq!(throttle.gap_ns(), Some(50_000_000));
        let unlimited = RtThrottle {
            runtime_us: -1,
            period_us: 1_000_000,
        };
        assert_eq!(unlimited.gap_ns(), None);
        let stalls = [
            Stall {
                cycle: 10,
                late_ns: 40_000_000,
                skipped_ticks: 39,
            },
            Stall {
                cycle: 2000,
                late_ns: 51_000_000,
                skipped_ticks: 50,
            },
            // Longer than the gap and its slack: something else.
            Stall {
                cycle: 5000,
                late_ns: 300_000_000,
                skipped_ticks: 299,
            },
        ];
        let mut config = Config::load(None, &[]).expect("the built-in default.toml");
        assert_eq!(
            attribute_to_throttle(&Layout::of(&config), Some(throttle), &stalls),
            None,
            "event waits: no busy-wait"
        );
        config.loop_.controller_wait = WaitStrategy::Spin;
        let layout = Layout::of(&config);
        assert!(layout.busy_wait_on_plant_cpu());
        assert_eq!(
            attribute_to_throttle(&layout, Some(throttle), &stalls),
            Some(ThrottleAttribution {
                stalls: 2,
                skipped_ticks: 89,
                gap_ms: 50.0
            })
        );
        assert_eq!(
            attribute_to_throttle(&layout, Some(unlimited), &stalls),
            None
        );
        assert_eq!(attribute_to_throttle(&layout, None, &stalls), None);
        assert_eq!(attribute_to_throttle(&layout, Some(throttle), &[]), None);
        // The controller spinning on another CPU does not stall the plant's.
        config.rt.controller.cpu = Some(1);
        assert_eq!(
            attribute_to_throttle(&Layout::of(&config), Some(throttle), &stalls),
            None
        );
    }
}
