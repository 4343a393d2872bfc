//! The mock printers' fault lists, `name=value,…` as given on the command line: one parser for every
//! mock, so each says only which names it knows and what each sets.

/// Why a fault list cannot be used.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FaultListError {
    /// An item without `=`.
    #[error("fault `{0}`: expected name=value")]
    NotNameValue(String),
    /// A value of the wrong kind or out of range.
    #[error("fault {name}={value}: {why}")]
    BadValue {
        /// The fault's name.
        name: String,
        /// Its value as given.
        value: String,
        /// What it must be.
        why: String,
    },
    /// A name this mock does not know.
    #[error("unknown fault `{name}` ({known})")]
    Unknown {
        /// The name as given.
        name: String,
        /// Which names the mock knows, in words.
        known: &'static str,
    },
}

/// One `name=value` of a fault list.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Fault<'a> {
    /// The fault's name.
    pub name: &'a str,
    /// Its value, unparsed.
    pub value: &'a str,
}

impl Fault<'_> {
    fn bad(&self, why: impl Into<String>) -> FaultListError {
        FaultListError::BadValue { name: self.name.into(), value: self.value.into(), why: why.into() }
    }

    /// The value as a probability in 0..=1.
    pub fn probability(&self) -> Result<f64, FaultListError> {
        let p: f64 = self.value.parse().map_err(|_| self.bad("not a number"))?;
        if (0.0..=1.0).contains(&p) {
            Ok(p)
        } else {
            Err(self.bad("a probability must lie in 0..=1"))
        }
    }

    /// The value as a layer index.
    pub fn layer(&self) -> Result<u32, FaultListError> {
        self.value.parse().map_err(|_| self.bad("not a layer index"))
    }

    /// The value as a whole number.
    pub fn count(&self) -> Result<u32, FaultListError> {
        self.value.parse().map_err(|_| self.bad("not a whole number"))
    }

    /// The value as seconds in 0..=`max`.
    pub fn seconds(&self, max: f64) -> Result<f64, FaultListError> {
        self.value
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && (0.0..=max).contains(s))
            .ok_or_else(|| self.bad(format!("seconds must lie in 0..={max}")))
    }

    /// The error for a name the mock does not know; `known` lists the ones it does.
    pub fn unknown(&self, known: &'static str) -> FaultListError {
        FaultListError::Unknown { name: self.name.into(), known }
    }
}

/// The items of `list` (comma-separated, blanks ignored), each split at its `=`.
pub(crate) fn fault_list(list: &str) -> impl Iterator<Item = Result<Fault<'_>, FaultListError>> {
    list.split(',').map(str::trim).filter(|i| !i.is_empty()).map(|item| {
        let (name, value) = item.split_once('=').ok_or_else(|| FaultListError::NotNameValue(item.into()))?;
        Ok(Fault { name: name.trim(), value: value.trim() })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn items_split_and_values_are_checked() {
        let items: Vec<Fault> = fault_list(" a=0.5, ,b=3 ").collect::<Result<_, _>>().unwrap();
        assert_eq!((items[0].name, items[1].value), ("a", "3"));
        assert_eq!(items[0].probability(), Ok(0.5));
        assert_eq!(items[1].layer(), Ok(3));
        assert!(items[1].probability().unwrap_err().to_string().contains("0..=1"));
        assert!(items[0].layer().is_err() && items[0].seconds(60.0).is_ok());
        assert!(fault_list("x").next().unwrap().unwrap_err().to_string().contains("name=value"));
    }
}
