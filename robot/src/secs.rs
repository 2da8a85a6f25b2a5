//! Serde helpers: durations as seconds (f64) in JSON, which is how a reader wants timestamps.

use serde::{de::Error, Deserialize, Deserializer, Serializer};
use std::time::Duration;

fn from_f64<E: Error>(v: f64) -> Result<Duration, E> {
    Duration::try_from_secs_f64(v).map_err(|e| E::custom(format!("{v} s is not a duration: {e}")))
}

/// `Duration` as seconds.
pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64())
}

/// `Duration` from seconds.
pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
    from_f64(f64::deserialize(d)?)
}

/// `Option<Duration>` as seconds or null.
pub mod opt {
    use super::*;

    /// Serialize.
    pub fn serialize<S: Serializer>(d: &Option<Duration>, s: S) -> Result<S::Ok, S::Error> {
        match d {
            Some(d) => s.serialize_some(&d.as_secs_f64()),
            None => s.serialize_none(),
        }
    }

    /// Deserialize.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Duration>, D::Error> {
        Option::<f64>::deserialize(d)?.map(from_f64).transpose()
    }
}

/// `[Option<Duration>; N]` as an array of seconds or nulls.
pub mod opt_array {
    use super::*;
    use serde::ser::SerializeTuple;

    /// Serialize.
    pub fn serialize<S: Serializer, const N: usize>(
        d: &[Option<Duration>; N],
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for x in d {
            t.serialize_element(&x.map(|d| d.as_secs_f64()))?;
        }
        t.end()
    }

    /// Deserialize.
    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[Option<Duration>; N], D::Error> {
        let v = Vec::<Option<f64>>::deserialize(d)?;
        if v.len() != N {
            return Err(D::Error::custom(format!(
                "expected {N} times, got {}",
                v.len()
            )));
        }
        let mut out = [None; N];
        for (o, x) in out.iter_mut().zip(v) {
            *o = x.map(from_f64).transpose()?;
        }
        Ok(out)
    }
}
