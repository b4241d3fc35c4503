//! Aggregations over the report's tables, with polars: counts and means per group, filters.
//! Results come back as ordered maps keyed by the group's integer keys, so every figure and
//! table drawn from them is in the same order on every run (polars' own group order is not
//! fixed).

use polars::prelude::*;
use std::collections::BTreeMap;

/// Rows of `df` whose string column `col` equals `value`.
pub(crate) fn where_str(df: &DataFrame, col: &str, value: &str) -> PolarsResult<DataFrame> {
    let mask = df.column(col)?.str()?.equal(value);
    df.filter(&mask)
}

/// Rows of `df` whose integer column `col` lies in `lo..=hi`.
pub(crate) fn where_between(
    df: &DataFrame,
    col: &str,
    lo: i64,
    hi: i64,
) -> PolarsResult<DataFrame> {
    let c = df.column(col)?.i64()?;
    let mask = c.gt_eq(lo) & c.lt_eq(hi);
    df.filter(&mask)
}

/// The values of a float column (nulls as None).
pub(crate) fn floats(df: &DataFrame, col: &str) -> PolarsResult<Vec<Option<f64>>> {
    Ok(df.column(col)?.f64()?.iter().collect())
}

/// The values of an integer column (nulls as None).
pub(crate) fn ints(df: &DataFrame, col: &str) -> PolarsResult<Vec<Option<i64>>> {
    Ok(df.column(col)?.i64()?.iter().collect())
}

/// Smallest value of an integer column.
pub(crate) fn min_int(df: &DataFrame, col: &str) -> PolarsResult<Option<i64>> {
    Ok(df.column(col)?.i64()?.min())
}

/// Largest value of an integer column.
pub(crate) fn max_int(df: &DataFrame, col: &str) -> PolarsResult<Option<i64>> {
    Ok(df.column(col)?.i64()?.max())
}

/// Rows per distinct value of the integer `keys` columns.
pub(crate) fn counts(df: &DataFrame, keys: &[&str]) -> PolarsResult<BTreeMap<Vec<i64>, u64>> {
    let mut out = BTreeMap::new();
    if df.height() == 0 || keys.is_empty() {
        return Ok(out);
    }
    let counted = df
        .group_by(keys.iter().copied())?
        .select([keys[0]])
        .count()?;
    let n = counted
        .column(&format!("{}_count", keys[0]))?
        .cast(&DataType::UInt64)?;
    let n = n.u64()?;
    let key_cols: Vec<&Int64Chunked> = keys
        .iter()
        .map(|k| counted.column(k).and_then(|c| c.i64()))
        .collect::<PolarsResult<_>>()?;
    for row in 0..counted.height() {
        let key: Option<Vec<i64>> = key_cols.iter().map(|c| c.get(row)).collect();
        if let Some(key) = key {
            out.insert(key, n.get(row).unwrap_or(0));
        }
    }
    Ok(out)
}

/// Means of the float `values` columns per distinct value of the integer `keys` columns
/// (None where a group has only nulls).
pub(crate) fn means(
    df: &DataFrame,
    keys: &[&str],
    values: &[&str],
) -> PolarsResult<BTreeMap<Vec<i64>, Vec<Option<f64>>>> {
    let mut out = BTreeMap::new();
    if df.height() == 0 || keys.is_empty() {
        return Ok(out);
    }
    let owned_keys: Vec<String> = keys.iter().map(|k| k.to_string()).collect();
    let owned_values: Vec<String> = values.iter().map(|v| v.to_string()).collect();
    let per_group = df.group_by(keys.iter().copied())?.apply(|g| {
        let mut cols: Vec<Column> = Vec::with_capacity(keys.len() + values.len());
        for k in &owned_keys {
            let first = g.column(k)?.i64()?.get(0);
            cols.push(Column::new(k.as_str().into(), [first]));
        }
        for (i, v) in owned_values.iter().enumerate() {
            let mean = g.column(v)?.as_materialized_series().mean();
            cols.push(Column::new(format!("mean_{i}").into(), [mean]));
        }
        DataFrame::new_infer_height(cols)
    })?;
    let key_cols: Vec<&Int64Chunked> = keys
        .iter()
        .map(|k| per_group.column(k).and_then(|c| c.i64()))
        .collect::<PolarsResult<_>>()?;
    let mean_cols: Vec<&Float64Chunked> = (0..values.len())
        .map(|i| per_group.column(&format!("mean_{i}")).and_then(|c| c.f64()))
        .collect::<PolarsResult<_>>()?;
    for row in 0..per_group.height() {
        let key: Option<Vec<i64>> = key_cols.iter().map(|c| c.get(row)).collect();
        if let Some(key) = key {
            out.insert(key, mean_cols.iter().map(|c| c.get(row)).collect());
        }
    }
    Ok(out)
}

/// The bin of `x` among `n` equal bins over `[lo, hi)`, values outside clamped to the end
/// bins; None for a missing or non-finite value.
pub(crate) fn bin_of(x: Option<f64>, lo: f64, hi: f64, n: usize) -> Option<i64> {
    let x = x.filter(|x| x.is_finite())?;
    let n = n.max(1);
    let w = (hi - lo) / n as f64;
    if w <= 0.0 {
        return Some(0);
    }
    Some((((x - lo) / w).floor() as i64).clamp(0, n as i64 - 1))
}

/// `df` with an integer column `name` holding the bin of each value of `col` (see [`bin_of`]).
pub(crate) fn with_bins(
    df: &DataFrame,
    col: &str,
    name: &str,
    lo: f64,
    hi: f64,
    n: usize,
) -> PolarsResult<DataFrame> {
    let bins: Vec<Option<i64>> = floats(df, col)?
        .into_iter()
        .map(|x| bin_of(x, lo, hi, n))
        .collect();
    let mut out = df.clone();
    out.with_column(Column::new(name.into(), bins))?;
    Ok(out)
}

/// `df` with a column `a_<k>` per column `cols[k]`: that value minus the row's mean over `cols`
/// (an action's advantage when `cols` are its Q-values); null where any of the row's is null.
pub(crate) fn with_advantages(df: &DataFrame, cols: &[String]) -> PolarsResult<DataFrame> {
    let values: Vec<Vec<Option<f64>>> = cols
        .iter()
        .map(|c| floats(df, c))
        .collect::<PolarsResult<_>>()?;
    let mut out = df.clone();
    for k in 0..cols.len() {
        let adv: Vec<Option<f64>> = (0..df.height())
            .map(|i| {
                let row: Option<Vec<f64>> = values.iter().map(|v| v[i]).collect();
                let row = row?;
                let mean = row.iter().sum::<f64>() / row.len() as f64;
                Some(row[k] - mean)
            })
            .collect();
        out.with_column(Column::new(format!("a_{k}").into(), adv))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> DataFrame {
        DataFrame::new_infer_height(vec![
            Column::new("policy".into(), ["a", "b", "a", "a", "b"]),
            Column::new("k".into(), [1i64, 1, 2, 1, 2]),
            Column::new(
                "x".into(),
                [Some(1.0), Some(2.0), Some(4.0), Some(3.0), None],
            ),
        ])
        .unwrap()
    }

    #[test]
    fn counts_and_means_per_group_in_key_order() {
        let df = frame();
        let c = counts(&df, &["k"]).unwrap();
        assert_eq!(
            c.into_iter().collect::<Vec<_>>(),
            vec![(vec![1], 3), (vec![2], 2)]
        );
        let m = means(&df, &["k"], &["x"]).unwrap();
        assert_eq!(m[&vec![1]], vec![Some(2.0)]);
        assert_eq!(m[&vec![2]], vec![Some(4.0)]);
        let a = where_str(&df, "policy", "a").unwrap();
        assert_eq!(a.height(), 3);
        assert_eq!(where_between(&df, "k", 2, 5).unwrap().height(), 2);
        assert_eq!(min_int(&df, "k").unwrap(), Some(1));
        assert!(counts(&df.head(Some(0)), &["k"]).unwrap().is_empty());
    }

    #[test]
    fn bins_clamp_and_skip_missing() {
        assert_eq!(bin_of(Some(-5.0), 0.0, 1.0, 4), Some(0));
        assert_eq!(bin_of(Some(0.3), 0.0, 1.0, 4), Some(1));
        assert_eq!(bin_of(Some(1.0), 0.0, 1.0, 4), Some(3));
        assert_eq!(bin_of(Some(f64::NAN), 0.0, 1.0, 4), None);
        assert_eq!(bin_of(None, 0.0, 1.0, 4), None);
        let df = with_bins(&frame(), "x", "b", 0.0, 4.0, 2).unwrap();
        assert_eq!(
            ints(&df, "b").unwrap(),
            vec![Some(0), Some(1), Some(1), Some(1), None]
        );
    }
}
