//! `api/openapi.yaml` as the tests read it: the YAML loaded as a `serde_json::Value`, its
//! operations, local `$ref`s followed, and the statuses of `ErrorCode`.

use std::collections::{BTreeMap, BTreeSet};

use serde_json::Value;

const FILE: &str = include_str!("../../../api/openapi.yaml");
const METHODS: &[&str] = &[
    "get", "put", "post", "delete", "patch", "head", "options", "trace",
];
/// The name and seq substituted into path templates.
const NAME: &str = "openapi-check";
const SEQ: &str = "1";

/// Reads YAML text as JSON values. Keys that YAML reads as numbers (`200:`) become strings, as
/// in JSON; a key that appears twice and a second document are errors, never a silent pick.
pub fn load(text: &str) -> Result<Value, String> {
    let yaml: serde_yaml_ng::Value = serde_yaml_ng::from_str(text).map_err(|e| e.to_string())?;
    serde_json::to_value(yaml).map_err(|e| e.to_string())
}

/// The API description.
pub fn api() -> Value {
    load(FILE).unwrap_or_else(|e| panic!("api/openapi.yaml: {e}"))
}

pub struct Operation<'a> {
    pub method: String,
    pub path: String,
    pub node: &'a Value,
    /// The path item, for its shared `parameters`.
    pub item: &'a Value,
}

impl Operation<'_> {
    /// `GET /v1/...`, for messages.
    pub fn name(&self) -> String {
        format!("{} {}", self.method.to_uppercase(), self.path)
    }
}

/// The entries of a mapping (none for anything else).
pub fn entries(v: &Value) -> impl Iterator<Item = (&String, &Value)> {
    v.as_object().into_iter().flatten()
}

/// The items of a sequence (none for anything else).
pub fn items(v: &Value) -> &[Value] {
    v.as_array().map_or(&[], Vec::as_slice)
}

pub fn operations(doc: &Value) -> Vec<Operation<'_>> {
    let paths = doc.get("paths").expect("api/openapi.yaml has `paths`");
    let mut ops = Vec::new();
    for (path, item) in entries(paths) {
        assert!(path.starts_with('/'), "`paths` key `{path}` is not a path");
        for (key, node) in entries(item) {
            if METHODS.contains(&key.as_str()) {
                ops.push(Operation {
                    method: key.clone(),
                    path: path.clone(),
                    node,
                    item,
                });
            } else {
                assert!(
                    ["parameters", "summary", "description", "servers"].contains(&key.as_str()),
                    "`{path}` has `{key}`, which is neither an HTTP method nor a path-item field"
                );
            }
        }
    }
    ops
}

/// The operation for (method, path template); it must be there.
pub fn operation<'a>(ops: &'a [Operation<'a>], method: &str, path: &str) -> &'a Operation<'a> {
    ops.iter()
        .find(|o| o.method == method && o.path == path)
        .unwrap_or_else(|| panic!("{method} {path} is in api/openapi.yaml"))
}

/// Follows a local `$ref` (`#/components/<kind>/<name>`).
pub fn resolve<'a>(doc: &'a Value, node: &'a Value) -> &'a Value {
    let Some(r) = node.get("$ref").and_then(Value::as_str) else {
        return node;
    };
    let mut at = doc;
    for part in r
        .strip_prefix("#/")
        .unwrap_or_else(|| panic!("`{r}` is not a local reference"))
        .split('/')
    {
        at = at
            .get(part)
            .unwrap_or_else(|| panic!("`{r}` points at nothing"));
    }
    resolve(doc, at)
}

/// `ErrorCode`'s codes, each with the status `x-codemerge-status` gives it.
pub fn error_statuses(doc: &Value) -> BTreeMap<String, u16> {
    let codes = doc
        .pointer("/components/schemas/ErrorCode")
        .expect("components.schemas.ErrorCode");
    let listed: BTreeSet<String> = items(codes.get("enum").expect("ErrorCode has an enum"))
        .iter()
        .map(|n| n.as_str().expect("codes are strings").to_string())
        .collect();
    let statuses: BTreeMap<String, u16> = entries(
        codes
            .get("x-codemerge-status")
            .expect("ErrorCode has x-codemerge-status"),
    )
    .map(|(k, v)| {
        let status = v.as_u64().and_then(|s| u16::try_from(s).ok());
        (
            k.clone(),
            status.unwrap_or_else(|| panic!("status of `{k}` is not a number")),
        )
    })
    .collect();
    assert_eq!(
        listed,
        statuses.keys().cloned().collect::<BTreeSet<_>>(),
        "ErrorCode's enum and x-codemerge-status list different codes"
    );
    statuses
}

/// A path template with its parameters filled in.
pub fn fill(path: &str) -> String {
    path.replace("{name}", NAME).replace("{seq}", SEQ)
}

#[test]
fn the_loader_refuses_a_repeated_key_and_a_second_document() {
    assert!(load("a: 1\na: 2\n").is_err(), "a repeated key");
    assert!(
        load("a:\n  b: 1\n  b: 2\n").is_err(),
        "a repeated nested key"
    );
    assert!(load("a: 1\n---\nb: 2\n").is_err(), "a second document");
    let v = load("'200':\n  d: >-\n    one\n    two\n404: x\nf: false\ns: []\n").unwrap();
    assert_eq!(v.pointer("/200/d"), Some(&Value::from("one two")));
    assert_eq!(
        v.get("404"),
        Some(&Value::from("x")),
        "a number key reads as text"
    );
    assert_eq!(v.get("f"), Some(&Value::Bool(false)));
    assert_eq!(v.get("s"), Some(&Value::Array(vec![])));
}
