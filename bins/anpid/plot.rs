//! `anpid report --plot`: PNG figures of a logged run.

use std::path::Path;

use anyhow::Context;

use anpid::log::LogContents;
use anpid::log::report::LogReport;

pub fn write_plots(log: &LogContents, report: &LogReport, dir: &Path) -> anyhow::Result<()> {
    let written = anpid::log::plot::write_plots(log, report, dir)
        .with_context(|| format!("cannot plot {}", log.path.display()))?;
    for path in written {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
