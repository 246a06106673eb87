//! The JSON every report prints: pretty, with the keys of every object sorted (serde_json's map
//! without `preserve_order`), as `--json` has always printed them — so a report's struct may
//! order its fields as reads best without changing one byte of its output.

use serde::Serialize;

/// `value` as pretty JSON, the keys of every object sorted.
pub fn to_sorted_json(value: &impl Serialize) -> serde_json::Result<String> {
    serde_json::to_string_pretty(&serde_json::to_value(value)?)
}
