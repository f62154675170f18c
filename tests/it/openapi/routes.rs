//! The route set and the shape of each operation: `paths` lists exactly
//! `codemerge::http::ROUTES`, operation ids are unique snake_case `<verb>_<resource>`, path
//! parameters are declared and every operation documents a success.

use std::collections::{BTreeMap, BTreeSet};

use serde_json::Value;

use super::doc::{api, entries, items, operations, resolve};

#[test]
fn the_file_lists_exactly_the_routers_routes() {
    let doc = api();
    let in_file: BTreeSet<(String, String)> = operations(&doc)
        .iter()
        .map(|o| (o.method.clone(), o.path.clone()))
        .collect();
    let in_router: BTreeSet<(String, String)> = codemerge::http::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(
        in_router.len(),
        codemerge::http::ROUTES.len(),
        "ROUTES lists a route twice"
    );
    let missing: Vec<_> = in_router.difference(&in_file).collect();
    let extra: Vec<_> = in_file.difference(&in_router).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "api/openapi.yaml and codemerge::http::ROUTES disagree.\n  in the router, missing from the file: {missing:?}\n  in the file, not in the router: {extra:?}"
    );
}

#[test]
fn every_operation_has_a_unique_snake_case_verb_resource_id() {
    let doc = api();
    let mut seen = BTreeMap::new();
    for op in operations(&doc) {
        let where_ = op.name();
        let id = op
            .node
            .get("operationId")
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("{where_} has no operationId"));
        let words: Vec<&str> = id.split('_').collect();
        assert!(
            words.len() >= 2
                && words.iter().all(|w| !w.is_empty()
                    && w.bytes()
                        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit())
                    && w.as_bytes()[0].is_ascii_lowercase()),
            "{where_}: operationId `{id}` is not snake_case `<verb>_<resource>`"
        );
        if let Some(other) = seen.insert(id.to_string(), where_.clone()) {
            panic!("operationId `{id}` is used by both {other} and {where_}");
        }
    }
}

#[test]
fn every_path_parameter_is_declared_and_every_operation_documents_a_success() {
    let doc = api();
    for op in operations(&doc) {
        let where_ = op.name();
        let declared: BTreeSet<String> = op
            .item
            .get("parameters")
            .into_iter()
            .chain(op.node.get("parameters"))
            .flat_map(items)
            .map(|p| resolve(&doc, p))
            .filter(|p| p.get("in").and_then(Value::as_str) == Some("path"))
            .map(|p| {
                p.get("name")
                    .and_then(Value::as_str)
                    .expect("a parameter has a name")
                    .to_string()
            })
            .collect();
        let templated: BTreeSet<String> = op
            .path
            .split('/')
            .filter_map(|s| s.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(str::to_string)
            .collect();
        assert_eq!(
            declared, templated,
            "{where_}: path parameters declared vs in the template"
        );
        let responses = op
            .node
            .get("responses")
            .unwrap_or_else(|| panic!("{where_} has no responses"));
        assert!(
            entries(responses).any(|(s, _)| s.starts_with('2')),
            "{where_} documents no 2xx response"
        );
    }
}
