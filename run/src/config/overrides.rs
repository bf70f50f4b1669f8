//! `--set key=value`: overriding any key of a config by its dotted path before validation.

use super::{ConfigError, RunConfigFile, invalid};

/// Sets `a.b.c = value` in a TOML table; the value is parsed as TOML (numbers, booleans,
/// arrays, quoted strings) and taken as a bare string otherwise. Below an array of tables, the
/// next part picks an element by index or by its `name` (`subtasks.0.epsilon=0.5`,
/// `subtasks.obstacle.epsilon=0.5`); an array the table does not have yet starts from the
/// embedded default's, so the other subtasks keep their defaults.
pub(super) fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), ConfigError> {
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| ConfigError::BadOverride(spec.to_owned()))?;
    let key = key.trim();
    if key.is_empty() || key.split('.').any(str::is_empty) {
        return Err(ConfigError::BadOverride(spec.to_owned()));
    }
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    let defaults =
        toml::Table::try_from(RunConfigFile::default()).expect("the default config serialises");
    let parts: Vec<&str> = key.split('.').collect();
    let (last, path) = parts.split_last().expect("split yields at least one part");
    let mut default_cur = Some(&defaults);
    let mut cur = table;
    let mut i = 0;
    while i < path.len() {
        let p = path[i];
        let default_here = default_cur.and_then(|t| t.get(p));
        let is_array = cur.get(p).map_or_else(
            || default_here.is_some_and(toml::Value::is_array),
            toml::Value::is_array,
        );
        if !is_array {
            if cur.get(p).is_none() && default_here.is_some_and(|d| !d.is_table()) {
                return Err(invalid(key, format!("{p} is a value, not a table")));
            }
            default_cur = default_here.and_then(toml::Value::as_table);
            cur = cur
                .entry(p)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| invalid(key, format!("{p} is not a table")))?;
            i += 1;
            continue;
        }
        let array = cur
            .entry(p)
            .or_insert_with(|| default_here.cloned().expect("checked: the default has it"))
            .as_array_mut()
            .expect("checked: an array");
        let Some(&pick) = path.get(i + 1) else {
            return Err(invalid(
                key,
                format!("name an entry of {p} by index or name, e.g. {p}.0.{last}"),
            ));
        };
        let names: Vec<String> = array
            .iter()
            .filter_map(|e| {
                e.get("name")
                    .and_then(toml::Value::as_str)
                    .map(str::to_owned)
            })
            .collect();
        let n = match pick.parse::<usize>() {
            Ok(n) if n < array.len() => n,
            Ok(n) => {
                return Err(invalid(
                    key,
                    format!("{p} has {} entries; {n} is out of range", array.len()),
                ));
            }
            Err(_) => names.iter().position(|x| x == pick).ok_or_else(|| {
                invalid(
                    key,
                    format!("{p} has no entry named {pick:?} (it has {names:?})"),
                )
            })?,
        };
        default_cur = None;
        cur = array[n]
            .as_table_mut()
            .ok_or_else(|| invalid(key, format!("{p}.{pick} is not a table")))?;
        i += 2;
    }
    cur.insert((*last).to_owned(), value);
    Ok(())
}
