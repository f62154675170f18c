//! An answer checked against what its operation documents: the status, the headers, and the
//! JSON body against its schema.

use std::collections::BTreeMap;

use serde_json::Value;

use super::app::{error_code, Answer};
use super::doc::{entries, items, resolve, Operation};

/// A checker for the JSON-schema subset api/openapi.yaml uses: `$ref`, `type` (one or a list),
/// `properties`, `required`, `additionalProperties: false`, `items`, `enum`, `const`, `oneOf`,
/// `anyOf`, `allOf`. Enough to catch a renamed, missing or extra field, or a value of the wrong
/// type.
pub fn check_schema(doc: &Value, schema: &Value, v: &Value, at: &str, errs: &mut Vec<String>) {
    let schema = resolve(doc, schema);
    for s in schema.get("allOf").map_or(&[][..], items) {
        check_schema(doc, s, v, at, errs);
    }
    if let Some(one) = schema.get("oneOf").or_else(|| schema.get("anyOf")) {
        let fits = items(one).iter().filter(|s| {
            let mut e = Vec::new();
            check_schema(doc, s, v, at, &mut e);
            e.is_empty()
        });
        if fits.count() == 0 {
            errs.push(format!("{at}: {v} fits none of the oneOf branches"));
        }
    }
    let types: Vec<&str> = match schema.get("type") {
        Some(Value::String(t)) => vec![t.as_str()],
        Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).collect(),
        _ => vec![],
    };
    if !types.is_empty() && !types.iter().any(|t| is_of_type(v, t)) {
        errs.push(format!("{at}: {v} is not of type {types:?}"));
        return;
    }
    if let Some(allowed) = schema.get("enum") {
        if !items(allowed).contains(v) {
            errs.push(format!("{at}: {v} is not one of {allowed}"));
        }
    }
    if let Some(c) = schema.get("const") {
        if c != v {
            errs.push(format!("{at}: {v} is not {c}"));
        }
    }
    if let Some(obj) = v.as_object() {
        for r in schema
            .get("required")
            .map_or(&[][..], items)
            .iter()
            .filter_map(Value::as_str)
        {
            if !obj.contains_key(r) {
                errs.push(format!("{at}: the required field `{r}` is missing"));
            }
        }
        let closed = schema.get("additionalProperties") == Some(&Value::Bool(false));
        for (k, val) in obj {
            match schema.get("properties").and_then(|p| p.get(k)) {
                Some(sub) => check_schema(doc, sub, val, &format!("{at}.{k}"), errs),
                None if closed => {
                    errs.push(format!("{at}: the field `{k}` is not in api/openapi.yaml"))
                }
                None => {}
            }
        }
    }
    if let (Some(arr), Some(sub)) = (v.as_array(), schema.get("items")) {
        for (i, x) in arr.iter().enumerate() {
            check_schema(doc, sub, x, &format!("{at}[{i}]"), errs);
        }
    }
}

fn is_of_type(v: &Value, t: &str) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_u64() || v.is_i64(),
        "number" => v.is_number(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        _ => true,
    }
}

/// Checks one answer against the operation's documented responses; returns what is wrong.
pub fn check_answer(
    doc: &Value,
    op: &Operation,
    a: &Answer,
    statuses: &BTreeMap<String, u16>,
) -> Vec<String> {
    let mut errs = Vec::new();
    let code = a.status.as_u16().to_string();
    let responses = op.node.get("responses");
    let Some(documented) = responses.and_then(|r| r.get(&code)) else {
        let listed: Vec<&String> = responses
            .into_iter()
            .flat_map(entries)
            .map(|(s, _)| s)
            .collect();
        errs.push(format!(
            "answered {code}, which is not among the documented {listed:?}; body: {}",
            String::from_utf8_lossy(&a.body)
        ));
        return errs;
    };
    let documented = resolve(doc, documented);
    for (h, _) in documented.get("headers").into_iter().flat_map(entries) {
        if !a.headers.contains_key(h.as_str()) {
            errs.push(format!("the documented header `{h}` is missing"));
        }
    }
    if let Some(len) = a.headers.get("content-length") {
        if len.to_str().ok().and_then(|l| l.parse::<usize>().ok()) != Some(a.body.len()) {
            errs.push(format!(
                "Content-Length {len:?} but the body is {} bytes",
                a.body.len()
            ));
        }
    }
    let content = documented.get("content");
    if content.is_none() && !a.body.is_empty() {
        errs.push(format!(
            "api/openapi.yaml documents no body, and one came: {}",
            String::from_utf8_lossy(&a.body)
        ));
    }
    if let Some(json) = content.and_then(|c| c.get("application/json")) {
        match serde_json::from_slice::<Value>(&a.body) {
            Err(e) => errs.push(format!(
                "the body is not JSON ({e}): {}",
                String::from_utf8_lossy(&a.body)
            )),
            Ok(v) => {
                if let Some(schema) = json.get("schema") {
                    check_schema(doc, schema, &v, "body", &mut errs);
                }
                if let Some(c) = error_code(a) {
                    if statuses.get(&c) != Some(&a.status.as_u16()) {
                        errs.push(format!(
                            "error `{c}` came with {code}, x-codemerge-status says {:?}",
                            statuses.get(&c)
                        ));
                    }
                }
            }
        }
    }
    errs
}
