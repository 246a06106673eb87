//! The deployment-test options of `anpid run`, `anpid report` and `anpid baseline`: a load
//! beside the measurement (`--stress`), CI gates (`--gate`, `--junit`) and cyclictest-format
//! stage histograms (`--hist-cyclictest`). The logic is in the layers below
//! ([`crate::platform::load`], [`crate::analysis::gate`], [`crate::analysis::cyclictest`]);
//! this wires it to options and files.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;

use super::files::BadInput;
use crate::analysis::cyclictest;
use crate::analysis::gate::{GateFile, GateReport, Metrics};
use crate::config::Config;
use crate::log::LogContents;
use crate::platform::load::{CorePlacement, LoadGuard, LoadOptions, LoadSpec};

/// `--stress SPEC`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct LoadArgs {
    /// Run stress-ng for the whole measurement: a preset (cpu, memory, io, scheduler, all; see
    /// the README for which core gets what) or `stress-ng:OPTIONS` (raw stress-ng options).
    #[arg(long, value_name = "SPEC")]
    pub stress: Option<LoadSpec>,
}

fn placement(config: &Config) -> CorePlacement {
    CorePlacement::for_this_machine(config.rt.plant.cpu, config.rt.logger.cpu)
}

impl LoadArgs {
    /// Before anything runs: stress-ng is installed and accepts the options (else bad input,
    /// exit 2).
    pub fn check(&self, config: &Config) -> anyhow::Result<()> {
        if let Some(spec) = &self.stress {
            crate::platform::load::probe(&crate::platform::load::plan(spec, &placement(config)))
                .with_context(|| format!("--stress {spec}"))?;
        }
        Ok(())
    }

    /// Starts the load, if one was asked for, with its files in `dir`; its workers are pinned
    /// by the plant's and the logger's CPUs in `config`. Writes what runs to `err`.
    pub fn start(
        &self,
        config: &Config,
        dir: &Path,
        planned: Duration,
        err: &mut dyn Write,
    ) -> anyhow::Result<Option<LoadGuard>> {
        let Some(spec) = &self.stress else {
            return Ok(None);
        };
        let guard = LoadGuard::start(
            spec,
            &placement(config),
            &LoadOptions {
                dir: dir.to_owned(),
                safety_timeout: crate::platform::load::safety_timeout_for(planned),
            },
        )
        .with_context(|| format!("cannot start the load `--stress {spec}`"))?;
        let description = guard.description();
        for instance in &description.instances {
            // Best effort: the load runs whether or not its reader is there.
            let _ = writeln!(
                err,
                "load: stress-ng {} on {}: {}",
                description.version,
                instance
                    .cpu
                    .map_or_else(|| "any CPU".to_owned(), |cpu| format!("CPU {cpu}")),
                instance.command_line
            );
        }
        Ok(Some(guard))
    }
}

impl LoadArgs {
    /// [`Self::start`] for a run: the load's description is also written into the run
    /// directory `dir`, beside the log it loaded.
    pub fn start_for_run(
        &self,
        config: &Config,
        dir: &Path,
        planned: Duration,
        err: &mut dyn Write,
    ) -> anyhow::Result<Option<LoadGuard>> {
        let load = self.start(config, dir, planned, err)?;
        if let Some(guard) = &load {
            crate::platform::load::write_run_description(dir, guard.description()).with_context(
                || format!("cannot write the load description into {}", dir.display()),
            )?;
        }
        Ok(load)
    }
}

/// `--gate`, `--junit`, `--hist-cyclictest`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GateArgs {
    /// Check the result against the TOML thresholds in FILE and print every gate; exit code 3
    /// when one fails (and the result itself is ok).
    #[arg(long, value_name = "FILE")]
    pub gate: Option<PathBuf>,
    /// Also write the gates' verdicts as JUnit XML to FILE.
    #[arg(long, value_name = "FILE", requires = "gate")]
    pub junit: Option<PathBuf>,
    /// Write every latency stage as a cyclictest `-h` histogram (1 µs buckets) to FILE.
    #[arg(long, value_name = "FILE")]
    pub hist_cyclictest: Option<PathBuf>,
}

/// An output file, created before anything runs so that an unwritable path is bad input.
struct Output {
    path: PathBuf,
    file: File,
}

fn create_output(path: &Path, what: &str) -> Result<Output, BadInput> {
    File::create(path)
        .map(|file| Output {
            path: path.to_owned(),
            file,
        })
        .map_err(|error| {
            BadInput(format!(
                "cannot create the {what} {}: {error}",
                path.display()
            ))
        })
}

impl Output {
    fn write(mut self, text: &str, what: &str) -> anyhow::Result<()> {
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.flush())
            .with_context(|| format!("cannot write the {what} {}", self.path.display()))
    }
}

/// The gate file, read, and the output files, created: everything [`GateArgs`] asks for,
/// checked before anything runs.
pub struct GateOutputs {
    gates: Option<GateFile>,
    junit: Option<Output>,
    histogram: Option<Output>,
}

impl GateArgs {
    /// Reads the gate file and creates the output files. `floor` says whether the result will
    /// carry a floor; a threshold on a floor ratio without one is bad input.
    pub fn prepare(&self, floor: Result<(), &str>) -> anyhow::Result<GateOutputs> {
        let gates = match &self.gate {
            None => None,
            Some(path) => {
                let gates = GateFile::load(path)?;
                if let (Err(why), Some(threshold)) = (floor, gates.floor_thresholds().next()) {
                    return Err(BadInput(format!(
                        "{}: `{}` compares with the floor, which {why}",
                        threshold.location, threshold.key
                    ))
                    .into());
                }
                Some(gates)
            }
        };
        Ok(GateOutputs {
            gates,
            junit: self
                .junit
                .as_deref()
                .map(|path| create_output(path, "JUnit file"))
                .transpose()?,
            histogram: self
                .hist_cyclictest
                .as_deref()
                .map(|path| create_output(path, "histogram"))
                .transpose()?,
        })
    }
}

impl GateOutputs {
    /// Writes the stage histogram of `log`, if `--hist-cyclictest` asked for one.
    pub fn write_histogram(&mut self, log: &LogContents) -> anyhow::Result<()> {
        let Some(output) = self.histogram.take() else {
            return Ok(());
        };
        let histogram = cyclictest::stage_histogram(
            log.timing
                .iter()
                .map(|timing| (timing.cycle, &timing.stamps)),
            log.late_torques.iter().map(|(late, _)| late),
            cyclictest::stage_bucket_count(log.config.period_ns()),
        );
        let comments = cyclictest::stage_comments(&log.path.display().to_string());
        output.write(&histogram.render(&comments), "histogram")
    }

    /// Whether a histogram is still to be written.
    pub fn wants_histogram(&self) -> bool {
        self.histogram.is_some()
    }

    /// Checks `metrics` against the gates, if any, and writes the JUnit file.
    pub fn evaluate(&mut self, metrics: &Metrics) -> anyhow::Result<Option<GateReport>> {
        let Some(gates) = &self.gates else {
            return Ok(None);
        };
        let report = gates.evaluate(metrics);
        if let Some(output) = self.junit.take() {
            output.write(&report.to_junit("anpid gates"), "JUnit file")?;
        }
        Ok(Some(report))
    }
}
