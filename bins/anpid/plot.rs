//! `anpid report --plot`: PNG figures of a logged run.

use std::path::Path;

use anpid::log::LogContents;
use anpid::log::report::LogReport;

pub fn write_plots(_log: &LogContents, _report: &LogReport, dir: &Path) -> anyhow::Result<()> {
    anyhow::bail!("--plot {}: plotting is not built yet", dir.display())
}
