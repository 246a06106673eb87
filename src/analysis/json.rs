//! The JSON every report prints: pretty, with the keys of every object sorted (serde_json's map
//! without `preserve_order`), as `--json` has always printed them — so a report's struct may
//! order its fields as reads best without changing one byte of its output.

use serde::Serialize;

/// `value` as pretty JSON, the keys of every object sorted.
pub fn to_sorted_json(value: &impl Serialize) -> serde_json::Result<String> {
    serde_json::to_string_pretty(&serde_json::to_value(value)?)
}

/// Serializes a field as its JSON value (keys sorted at every level), for a field whose bytes
/// must stay those of the `serde_json::Value` it once was.
pub fn serialize_sorted<S: serde::Serializer, T: Serialize>(
    value: &T,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    use serde::ser::Error as _;
    serde_json::to_value(value)
        .map_err(S::Error::custom)?
        .serialize(serializer)
}
