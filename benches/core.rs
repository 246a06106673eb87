//! The pure core: one controller step of each kind, the RBF network, one plant sample, and a
//! whole 25 s scenario. `cargo bench --bench core`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector2;

use anpid::config::Config;
use anpid::model::arm::{ArmParams, ArmState, TorqueSwitch};
use anpid::model::control::rbf::{RbfActivations, RbfParams};
use anpid::model::control::{ControllerKind, ControllerParams, FlexiblePid, SensorSample};
use anpid::model::reference::ReferenceSpec;
use anpid::sim;

fn controller_steps(c: &mut Criterion) {
    let reference = ReferenceSpec::case2_circle();
    for kind in ControllerKind::PAPER {
        let mut controller = FlexiblePid::new(
            kind,
            ControllerParams::default(),
            RbfParams::default(),
            ArmParams::default(),
            1e-3,
        );
        let sensor = SensorSample {
            q: Vector2::new(-0.6, 1.9),
            dq: Vector2::new(0.4, -0.2),
            ..Default::default()
        };
        let mut k = 0u64;
        c.bench_function(&format!("controller_step/{kind}"), |b| {
            b.iter(|| {
                let t = k as f64 * 1e-3;
                k = (k + 1) % 25_000;
                black_box(controller.step(black_box(&sensor), t, &reference.sample(t)))
            })
        });
    }
}

fn rbf(c: &mut Criterion) {
    let params = RbfParams::default();
    let z = [-0.6, 1.9, 0.4, -0.2];
    let mut xi = RbfActivations::zeros();
    c.bench_function("rbf/factorised", |b| {
        b.iter(|| {
            params.activations(black_box(&z), &mut xi);
            black_box(&xi);
        })
    });
    c.bench_function("rbf/naive_256", |b| {
        b.iter(|| {
            params.activations_naive(black_box(&z), &mut xi);
            black_box(&xi);
        })
    });
}

fn plant_sample(c: &mut Criterion) {
    let arm = ArmParams::default();
    let state = ArmState {
        q: Vector2::new(-0.6, 1.9),
        dq: Vector2::new(0.4, -0.2),
    };
    let tau = Vector2::new(1.0, -0.5);
    // The plant's integrator: sines rotated from one `sin_cos` per sample.
    c.bench_function("plant_sample/rk4x10", |b| {
        b.iter(|| black_box(arm.integrate(black_box(&state), &tau, 1e-3, 10)))
    });
    // The arithmetic before it (physics version 2): `sin_cos` at every RK4 stage.
    c.bench_function("plant_sample/rk4x10_sin_cos", |b| {
        b.iter(|| {
            let mut next = *black_box(&state);
            for _ in 0..10 {
                next = arm.rk4_step(&next, &tau, 1e-4);
            }
            black_box(next)
        })
    });
    // A command arriving 325 µs into the sample: one substep split in two.
    let switches = [
        TorqueSwitch {
            offset_ns: 0,
            applied: Vector2::new(0.5, 0.5),
        },
        TorqueSwitch {
            offset_ns: 325_000,
            applied: tau,
        },
    ];
    c.bench_function("plant_sample/rk4x10_switched", |b| {
        b.iter(|| {
            black_box(arm.integrate_switched(black_box(&state), &switches, 1e-3, 1_000_000, 10))
        })
    });
}

fn whole_scenario(c: &mut Criterion) {
    let mut group = c.benchmark_group("scenario_25s");
    group.sample_size(20);
    for kind in ControllerKind::PAPER {
        let mut config = Config::builtin("case2_circle").expect("built-in config");
        config.run.controller = kind;
        group.bench_function(kind.name(), |b| {
            b.iter(|| black_box(sim::run(&config).expect("the scenario runs")))
        });
    }
    group.finish();
}

criterion_group!(benches, controller_steps, rbf, plant_sample, whole_scenario);
criterion_main!(benches);
