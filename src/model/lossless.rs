//! Serde helpers that keep non-finite numbers: JSON has no NaN or infinity, and serde_json
//! writes them as `null`, which then fails to read back as a number — so a summary holding a NaN
//! used to vanish, error and all. These write a non-finite value as the string `"NaN"`,
//! `"inf"` or `"-inf"` and read numbers, those strings and `null` (as NaN) back.
//!
//! Use with `#[serde(with = "crate::model::lossless::f64")]` and friends.

use serde::de::{self, Deserializer};
use serde::ser::Serializer;
use serde::{Deserialize, Serialize};

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum Wire {
    Number(f64),
    Text(String),
    Null(()),
}

fn to_wire(value: f64) -> Wire {
    if value.is_finite() {
        Wire::Number(value)
    } else if value.is_nan() {
        Wire::Text("NaN".into())
    } else if value > 0.0 {
        Wire::Text("inf".into())
    } else {
        Wire::Text("-inf".into())
    }
}

fn from_wire<E: de::Error>(wire: Wire) -> Result<f64, E> {
    match wire {
        Wire::Number(value) => Ok(value),
        Wire::Null(()) => Ok(f64::NAN),
        Wire::Text(text) => match text.as_str() {
            "NaN" | "nan" => Ok(f64::NAN),
            "inf" | "+inf" | "Infinity" => Ok(f64::INFINITY),
            "-inf" | "-Infinity" => Ok(f64::NEG_INFINITY),
            other => Err(E::custom(format!(
                "`{other}` is not a number (expected a number, \"NaN\", \"inf\" or \"-inf\")"
            ))),
        },
    }
}

pub mod f64 {
    use super::*;

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        to_wire(*value).serialize(serializer)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        from_wire(Wire::deserialize(deserializer)?)
    }
}

pub mod array {
    use super::*;

    pub fn serialize<S: Serializer, const N: usize>(
        values: &[f64; N],
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        serializer.collect_seq(values.iter().map(|value| to_wire(*value)))
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        deserializer: D,
    ) -> Result<[f64; N], D::Error> {
        let wires = Vec::<Wire>::deserialize(deserializer)?;
        if wires.len() != N {
            return Err(de::Error::invalid_length(
                wires.len(),
                &"an array of numbers",
            ));
        }
        let mut values = [0.0; N];
        for (value, wire) in values.iter_mut().zip(wires) {
            *value = from_wire(wire)?;
        }
        Ok(values)
    }
}

pub mod option_array {
    use super::*;

    pub fn serialize<S: Serializer, const N: usize>(
        values: &Option<[f64; N]>,
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        match values {
            Some(values) => serializer.collect_seq(values.iter().map(|value| to_wire(*value))),
            None => serializer.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        deserializer: D,
    ) -> Result<Option<[f64; N]>, D::Error> {
        let Some(wires) = Option::<Vec<Wire>>::deserialize(deserializer)? else {
            return Ok(None);
        };
        if wires.len() != N {
            return Err(de::Error::invalid_length(
                wires.len(),
                &"an array of numbers",
            ));
        }
        let mut values = [0.0; N];
        for (value, wire) in values.iter_mut().zip(wires) {
            *value = from_wire(wire)?;
        }
        Ok(Some(values))
    }
}

#[cfg(test)]
mod tests {
    use serde::{Deserialize, Serialize};

    #[derive(Debug, Serialize, Deserialize, PartialEq)]
    struct Sample {
        #[serde(with = "super::f64")]
        scalar: f64,
        #[serde(with = "super::array")]
        pair: [f64; 2],
        #[serde(with = "super::option_array")]
        maybe: Option<[f64; 2]>,
    }

    #[test]
    fn non_finite_numbers_survive_a_round_trip() {
        let sample = Sample {
            scalar: f64::NAN,
            pair: [f64::INFINITY, -0.5],
            maybe: Some([f64::NEG_INFINITY, 1.0]),
        };
        let text = serde_json::to_string(&sample).unwrap();
        assert_eq!(
            text,
            r#"{"scalar":"NaN","pair":["inf",-0.5],"maybe":["-inf",1.0]}"#
        );
        let back: Sample = serde_json::from_str(&text).unwrap();
        assert!(back.scalar.is_nan());
        assert_eq!(back.pair, [f64::INFINITY, -0.5]);
        assert_eq!(back.maybe, Some([f64::NEG_INFINITY, 1.0]));
        let old: Sample =
            serde_json::from_str(r#"{"scalar":null,"pair":[1,2],"maybe":null}"#).unwrap();
        assert!(old.scalar.is_nan());
        assert!(
            serde_json::from_str::<Sample>(r#"{"scalar":"x","pair":[1,2],"maybe":null}"#).is_err()
        );
    }
}
