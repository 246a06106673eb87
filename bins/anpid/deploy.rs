//! How the gate table is printed beside a report.

use anpid::analysis::gate::GateReport;

/// Prints the gate table: to stdout beside a text report, to stderr beside JSON (stdout then
/// stays one JSON document).
pub fn print_gates(report: &GateReport, json: bool) {
    if json {
        eprint!("{}", report.render());
    } else {
        print!("{}", report.render());
    }
}
