//! Keeps `api/openapi.yaml` and the router in step: the same (method, path) set as
//! `codemerge::http::ROUTES`, unique snake_case operation ids, every route answering in the real
//! app with a status (and, for JSON, a body) that the file documents, the roles of
//! `x-codemerge-role` enforced as written, and the same error codes (with their statuses) as
//! `src/http/*.rs` produces.
//!
//! There is no YAML crate among the dependencies, so the file is read with the small block-YAML
//! reader below. It accepts only the layout the file's header describes (two-space indents, block
//! mappings and sequences, block scalars for long text) and fails with a line number on
//! anything else, so a file outside that subset is an error, never a silent misreading.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use codemerge::http::auth::{Auth, Role, Token};
use serde_json::Value;
use tower::ServiceExt;

const SPEC: &str = include_str!("../../api/openapi.yaml");
const ERROR_RS: &str = include_str!("../../src/http/error.rs");
const METHODS: &[&str] = &[
    "get", "put", "post", "delete", "patch", "head", "options", "trace",
];
/// The name and seq substituted into path templates.
const NAME: &str = "openapi-check";
const SEQ: &str = "1";

// ---------------------------------------------------------------------------------------------
// A reader for the block-YAML subset the spec file keeps to.

#[derive(Debug)]
enum Node {
    Map(Vec<(String, Node)>),
    Seq(Vec<Node>),
    Scalar(String),
}

impl Node {
    fn get(&self, key: &str) -> Option<&Node> {
        match self {
            Node::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }
    fn entries(&self) -> &[(String, Node)] {
        match self {
            Node::Map(m) => m,
            _ => &[],
        }
    }
    fn items(&self) -> &[Node] {
        match self {
            Node::Seq(s) => s,
            _ => &[],
        }
    }
    fn str(&self) -> Option<&str> {
        match self {
            Node::Scalar(s) => Some(s),
            _ => None,
        }
    }
}

#[derive(Clone)]
struct Line {
    no: usize,
    indent: usize,
    text: String,
}

struct Reader {
    lines: Vec<Line>,
    pos: usize,
}

fn parse_yaml(src: &str) -> Result<Node, String> {
    let mut lines = Vec::new();
    for (i, raw) in src.lines().enumerate() {
        if raw.contains('\t') {
            return Err(format!("line {}: a tab; indent with spaces", i + 1));
        }
        let t = raw.trim_end();
        let body = t.trim_start();
        if body.is_empty() || body.starts_with('#') {
            continue;
        }
        if body == "---" || body == "..." {
            return Err(format!("line {}: one document only", i + 1));
        }
        lines.push(Line {
            no: i + 1,
            indent: t.len() - body.len(),
            text: body.to_string(),
        });
    }
    if lines.is_empty() {
        return Err("the file is empty".into());
    }
    if lines[0].indent != 0 {
        return Err(format!(
            "line {}: the top level starts at column 0",
            lines[0].no
        ));
    }
    let mut r = Reader { lines, pos: 0 };
    let node = r.block(0)?;
    if let Some(l) = r.lines.get(r.pos) {
        return Err(format!("line {}: unexpected indentation", l.no));
    }
    Ok(node)
}

/// `key: rest` or `key:`; the key may be quoted.
fn split_key(text: &str) -> Option<(String, String)> {
    if let Some(q) = text.chars().next().filter(|c| *c == '\'' || *c == '"') {
        let end = text[1..].find(q)? + 1;
        let after = &text[end + 1..];
        let rest = after.strip_prefix(':')?;
        if !(rest.is_empty() || rest.starts_with(' ')) {
            return None;
        }
        return Some((text[1..end].to_string(), rest.trim().to_string()));
    }
    if let Some(i) = text.find(": ") {
        return Some((text[..i].to_string(), text[i + 2..].trim().to_string()));
    }
    text.strip_suffix(':')
        .map(|k| (k.to_string(), String::new()))
}

fn unquote(s: &str) -> String {
    if s.len() >= 2 && s.starts_with('\'') && s.ends_with('\'') {
        return s[1..s.len() - 1].replace("''", "'");
    }
    if s.len() >= 2 && s.starts_with('"') && s.ends_with('"') {
        return s[1..s.len() - 1]
            .replace("\\n", "\n")
            .replace("\\\"", "\"")
            .replace("\\\\", "\\");
    }
    s.to_string()
}

impl Reader {
    fn peek(&self) -> Option<&Line> {
        self.lines.get(self.pos)
    }

    fn block(&mut self, indent: usize) -> Result<Node, String> {
        let l = self.peek().ok_or("unexpected end of file")?;
        if l.indent % 2 != 0 {
            return Err(format!("line {}: indent by two spaces per level", l.no));
        }
        if l.text == "-" || l.text.starts_with("- ") {
            self.seq(indent)
        } else {
            self.map(indent)
        }
    }

    fn map(&mut self, indent: usize) -> Result<Node, String> {
        let mut entries: Vec<(String, Node)> = Vec::new();
        while let Some(l) = self.peek().filter(|l| l.indent == indent).cloned() {
            if l.text == "-" || l.text.starts_with("- ") {
                return Err(format!(
                    "line {}: a sequence item where a key was expected",
                    l.no
                ));
            }
            let (key, rest) = split_key(&l.text)
                .ok_or_else(|| format!("line {}: expected `key: value`", l.no))?;
            if entries.iter().any(|(k, _)| *k == key) {
                return Err(format!("line {}: key `{key}` appears twice", l.no));
            }
            self.pos += 1;
            let value = self.value(indent, &rest, l.no)?;
            entries.push((key, value));
        }
        if let Some(l) = self.peek().filter(|l| l.indent > indent) {
            return Err(format!("line {}: unexpected indentation", l.no));
        }
        Ok(Node::Map(entries))
    }

    fn seq(&mut self, indent: usize) -> Result<Node, String> {
        let mut items = Vec::new();
        while let Some(l) = self
            .peek()
            .filter(|l| l.indent == indent && (l.text == "-" || l.text.starts_with("- ")))
            .cloned()
        {
            let rest = l.text[1..].trim_start().to_string();
            if split_key(&rest).is_some() {
                // `- key: value` starts a mapping whose keys sit two columns in.
                self.lines[self.pos] = Line {
                    no: l.no,
                    indent: indent + 2,
                    text: rest,
                };
                items.push(self.map(indent + 2)?);
            } else {
                self.pos += 1;
                items.push(self.value(indent, &rest, l.no)?);
            }
        }
        if let Some(l) = self.peek().filter(|l| l.indent > indent) {
            return Err(format!("line {}: unexpected indentation", l.no));
        }
        Ok(Node::Seq(items))
    }

    /// The value after `key:` (or `-`) of a line at `indent`.
    fn value(&mut self, indent: usize, rest: &str, no: usize) -> Result<Node, String> {
        if rest.is_empty() {
            return match self.peek() {
                Some(l) if l.indent > indent => {
                    if l.indent != indent + 2 {
                        return Err(format!("line {}: indent by two spaces per level", l.no));
                    }
                    self.block(indent + 2)
                }
                Some(l) if l.indent == indent && l.text.starts_with("- ") => Err(format!(
                    "line {}: indent a sequence two spaces under its key",
                    l.no
                )),
                _ => Ok(Node::Scalar(String::new())),
            };
        }
        let first = rest.as_bytes()[0];
        if (first == b'|' || first == b'>') && matches!(&rest[1..], "" | "-" | "+") {
            let mut parts = Vec::new();
            while let Some(l) = self.peek().filter(|l| l.indent > indent) {
                parts.push(l.text.clone());
                self.pos += 1;
            }
            return Ok(Node::Scalar(parts.join(if first == b'|' {
                "\n"
            } else {
                " "
            })));
        }
        if first == b'&' || first == b'*' || rest.starts_with("!!") {
            return Err(format!(
                "line {no}: anchors, aliases and tags are outside the subset"
            ));
        }
        if (first == b'[' && !rest.ends_with(']')) || (first == b'{' && !rest.ends_with('}')) {
            return Err(format!("line {no}: a flow collection must fit on one line"));
        }
        if let Some(l) = self.peek().filter(|l| l.indent > indent) {
            return Err(format!(
                "line {}: a scalar continued on the next line; use a block scalar (`>-`)",
                l.no
            ));
        }
        Ok(Node::Scalar(unquote(rest)))
    }
}

// ---------------------------------------------------------------------------------------------
// The spec, as the tests need it.

fn spec() -> Node {
    parse_yaml(SPEC).unwrap_or_else(|e| panic!("api/openapi.yaml: {e}"))
}

struct Operation<'a> {
    method: String,
    path: String,
    node: &'a Node,
    /// The path item, for its shared `parameters`.
    item: &'a Node,
}

fn operations(doc: &Node) -> Vec<Operation<'_>> {
    let paths = doc.get("paths").expect("api/openapi.yaml has `paths`");
    let mut ops = Vec::new();
    for (path, item) in paths.entries() {
        assert!(path.starts_with('/'), "`paths` key `{path}` is not a path");
        for (key, node) in item.entries() {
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

/// Follows a local `$ref` (`#/components/<kind>/<name>`).
fn resolve<'a>(doc: &'a Node, node: &'a Node) -> &'a Node {
    let Some(r) = node.get("$ref").and_then(Node::str) else {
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

fn error_statuses(doc: &Node) -> BTreeMap<String, u16> {
    let codes = doc
        .get("components")
        .and_then(|c| c.get("schemas"))
        .and_then(|s| s.get("ErrorCode"))
        .expect("components.schemas.ErrorCode");
    let listed: BTreeSet<String> = codes
        .get("enum")
        .expect("ErrorCode has an enum")
        .items()
        .iter()
        .map(|n| n.str().expect("codes are scalars").to_string())
        .collect();
    let statuses: BTreeMap<String, u16> = codes
        .get("x-codemerge-status")
        .expect("ErrorCode has x-codemerge-status")
        .entries()
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.str()
                    .and_then(|s| s.parse().ok())
                    .unwrap_or_else(|| panic!("status of `{k}` is not a number")),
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

fn fill(path: &str) -> String {
    path.replace("{name}", NAME).replace("{seq}", SEQ)
}

// ---------------------------------------------------------------------------------------------
// (1) and (2): the route set and the operation ids.

#[test]
fn the_spec_lists_exactly_the_routers_routes() {
    let doc = spec();
    let in_spec: BTreeSet<(String, String)> = operations(&doc)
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
    let missing: Vec<_> = in_router.difference(&in_spec).collect();
    let extra: Vec<_> = in_spec.difference(&in_router).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "api/openapi.yaml and codemerge::http::ROUTES disagree.\n  in the router, missing from the spec: {missing:?}\n  in the spec, not in the router: {extra:?}"
    );
}

#[test]
fn every_operation_has_a_unique_snake_case_verb_resource_id() {
    let doc = spec();
    let mut seen = BTreeMap::new();
    for op in operations(&doc) {
        let where_ = format!("{} {}", op.method.to_uppercase(), op.path);
        let id = op
            .node
            .get("operationId")
            .and_then(Node::str)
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
    let doc = spec();
    for op in operations(&doc) {
        let where_ = format!("{} {}", op.method.to_uppercase(), op.path);
        let declared: BTreeSet<String> = op
            .item
            .get("parameters")
            .into_iter()
            .chain(op.node.get("parameters"))
            .flat_map(Node::items)
            .map(|p| resolve(&doc, p))
            .filter(|p| p.get("in").and_then(Node::str) == Some("path"))
            .map(|p| {
                p.get("name")
                    .and_then(Node::str)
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
            responses.entries().iter().any(|(s, _)| s.starts_with('2')),
            "{where_} documents no 2xx response"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// (3): every route exists in the real app and answers as documented.

/// A small valid safetensors file: one F32 tensor `w` of 3 values.
fn safetensors_file() -> Vec<u8> {
    let mut header = br#"{"w":{"dtype":"F32","shape":[3],"data_offsets":[0,12]}}"#.to_vec();
    while !header.len().is_multiple_of(8) {
        header.push(b' ');
    }
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&header);
    for v in [0.5f32, -1.0, 2.0] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

const BOUNDARY: &str = "openapi-check-boundary";

fn entry_form() -> Vec<u8> {
    let mut b = Vec::new();
    let mut part = |name: &str, ctype: &str, data: &[u8]| {
        b.extend_from_slice(format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"\r\nContent-Type: {ctype}\r\n\r\n").as_bytes());
        b.extend_from_slice(data);
        b.extend_from_slice(b"\r\n");
    };
    part("fingerprint", "application/json", b"[1, 0, 2]");
    part("metadata", "application/json", br#"{"step": 1}"#);
    part(
        "checkpoint",
        "application/octet-stream",
        &safetensors_file(),
    );
    b.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    b
}

/// A request that should succeed on a codebook set up by [`setup`]; routes without a body of
/// their own get an empty one.
fn request(method: &str, path: &str, token: Option<&str>) -> Request<Body> {
    let (ctype, body): (Option<String>, Vec<u8>) = match (method, path) {
        ("put", "/v1/codebooks/{name}") => (
            Some("application/json".into()),
            br#"{"fingerprint_dim": 3}"#.to_vec(),
        ),
        ("put", "/v1/codebooks/{name}/base") => {
            (Some("application/octet-stream".into()), safetensors_file())
        }
        ("post", "/v1/codebooks/{name}/entries") => (
            Some(format!("multipart/form-data; boundary={BOUNDARY}")),
            entry_form(),
        ),
        ("post", _) => (Some("application/json".into()), b"{}".to_vec()),
        _ => (None, Vec::new()),
    };
    let mut r = Request::builder()
        .method(method.to_uppercase().as_str())
        .uri(fill(path));
    if let Some(t) = ctype {
        r = r.header("content-type", t);
    }
    if let Some(t) = token {
        r = r.header("authorization", format!("Bearer {t}"));
    }
    r.body(Body::from(body)).expect("a valid request")
}

struct Answer {
    status: StatusCode,
    headers: axum::http::HeaderMap,
    body: Vec<u8>,
}

async fn send(app: &axum::Router, req: Request<Body>) -> Answer {
    let resp = app
        .clone()
        .oneshot(req)
        .await
        .expect("the router is infallible");
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = axum::body::to_bytes(resp.into_body(), usize::MAX)
        .await
        .expect("the body streams to the end")
        .to_vec();
    Answer {
        status,
        headers,
        body,
    }
}

fn error_code(a: &Answer) -> Option<String> {
    let v: Value = serde_json::from_slice(&a.body).ok()?;
    v.get("error")?.get("code")?.as_str().map(str::to_string)
}

/// What a request to a path or method the router does not have gets: 405 `method_not_allowed`
/// for a known path, our fallback's 404 `not_found` otherwise.
fn unrouted(a: &Answer) -> bool {
    a.status == StatusCode::METHOD_NOT_ALLOWED
        || (a.status == StatusCode::NOT_FOUND && error_code(a).as_deref() == Some("not_found"))
}

/// Runs non-deleting routes first, then deletes, deepest path first (the entry before its
/// codebook), so that each request finds what it needs.
fn in_run_order() -> Vec<(&'static str, &'static str)> {
    let mut routes = codemerge::http::ROUTES.to_vec();
    routes.sort_by_key(|(m, p)| {
        (
            *m == "delete",
            std::cmp::Reverse(if *m == "delete" { p.len() } else { 0 }),
        )
    });
    routes
}

fn app_in(dir: &Path, auth: Auth) -> axum::Router {
    let (app, _svc) = codemerge::open_app(dir, Default::default(), Default::default(), auth)
        .expect("the app opens");
    app
}

/// A checker for the JSON-schema subset the spec uses: `$ref`, `type` (one or a list),
/// `properties`, `required`, `additionalProperties: false`, `items`, `enum`, `const`, `oneOf`,
/// `allOf`. Enough to catch a renamed, missing or extra field, or a value of the wrong type.
fn check_schema(doc: &Node, schema: &Node, v: &Value, at: &str, errs: &mut Vec<String>) {
    let schema = resolve(doc, schema);
    if let Some(all) = schema.get("allOf") {
        for s in all.items() {
            check_schema(doc, s, v, at, errs);
        }
    }
    if let Some(one) = schema.get("oneOf").or_else(|| schema.get("anyOf")) {
        let fits = one.items().iter().filter(|s| {
            let mut e = Vec::new();
            check_schema(doc, s, v, at, &mut e);
            e.is_empty()
        });
        if fits.count() == 0 {
            errs.push(format!("{at}: {v} fits none of the oneOf branches"));
        }
    }
    let types: Vec<&str> = match schema.get("type") {
        Some(Node::Scalar(t)) => vec![t.as_str()],
        Some(Node::Seq(ts)) => ts.iter().filter_map(Node::str).collect(),
        _ => vec![],
    };
    let is = |t: &str| match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_u64() || v.is_i64(),
        "number" => v.is_number(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        _ => true,
    };
    if !types.is_empty() && !types.iter().any(|t| is(t)) {
        errs.push(format!("{at}: {v} is not of type {types:?}"));
        return;
    }
    if let Some(e) = schema.get("enum") {
        let allowed: Vec<&str> = e.items().iter().filter_map(Node::str).collect();
        if let Some(s) = v.as_str() {
            if !allowed.contains(&s) {
                errs.push(format!("{at}: `{s}` is not one of {allowed:?}"));
            }
        }
    }
    if let (Some(c), Some(s)) = (schema.get("const").and_then(Node::str), v.as_str()) {
        if c != s {
            errs.push(format!("{at}: {s:?} is not {c:?}"));
        }
    }
    if let Some(obj) = v.as_object() {
        let props = schema.get("properties");
        for r in schema
            .get("required")
            .map(Node::items)
            .unwrap_or_default()
            .iter()
            .filter_map(Node::str)
        {
            if !obj.contains_key(r) {
                errs.push(format!("{at}: the required field `{r}` is missing"));
            }
        }
        for (k, val) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(sub) => check_schema(doc, sub, val, &format!("{at}.{k}"), errs),
                None if schema.get("additionalProperties").and_then(Node::str) == Some("false") => {
                    errs.push(format!("{at}: the field `{k}` is not in the spec"))
                }
                None => {}
            }
        }
    }
    if let (Some(arr), Some(items)) = (v.as_array(), schema.get("items")) {
        for (i, x) in arr.iter().enumerate() {
            check_schema(doc, items, x, &format!("{at}[{i}]"), errs);
        }
    }
}

/// Checks one answer against the operation's documented responses; returns what is wrong.
fn check_answer(
    doc: &Node,
    op: &Operation,
    a: &Answer,
    statuses: &BTreeMap<String, u16>,
) -> Vec<String> {
    let mut errs = Vec::new();
    let code = a.status.as_u16().to_string();
    let Some(documented) = op.node.get("responses").and_then(|r| r.get(&code)) else {
        let listed: Vec<&String> = op
            .node
            .get("responses")
            .map(Node::entries)
            .unwrap_or_default()
            .iter()
            .map(|(s, _)| s)
            .collect();
        errs.push(format!(
            "answered {code}, which is not among the documented {listed:?}; body: {}",
            String::from_utf8_lossy(&a.body)
        ));
        return errs;
    };
    let documented = resolve(doc, documented);
    for (h, _) in documented
        .get("headers")
        .map(Node::entries)
        .unwrap_or_default()
    {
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
            "the spec documents no body, and one came: {}",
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
                            "error `{c}` came with {code}, the spec says {:?}",
                            statuses.get(&c)
                        ));
                    }
                }
            }
        }
    }
    errs
}

#[tokio::test]
async fn every_route_exists_in_the_real_app_and_answers_as_documented() {
    let doc = spec();
    let statuses = error_statuses(&doc);
    let dir = tempfile::tempdir().unwrap();
    let app = app_in(dir.path(), Auth::default());

    // The detector itself: a path the router lacks and a method it lacks are both caught.
    let nowhere = send(
        &app,
        Request::builder()
            .uri("/v1/nowhere")
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert!(
        unrouted(&nowhere),
        "an unknown path answered {} {:?}",
        nowhere.status,
        String::from_utf8_lossy(&nowhere.body)
    );
    let wrong = send(
        &app,
        Request::builder()
            .method("PATCH")
            .uri(fill("/v1/codebooks/{name}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert!(
        unrouted(&wrong),
        "an unknown method answered {}",
        wrong.status
    );

    // A codebook with a base and entry 1, so that every route has something to answer about.
    for (m, p) in [
        ("put", "/v1/codebooks/{name}"),
        ("put", "/v1/codebooks/{name}/base"),
        ("post", "/v1/codebooks/{name}/entries"),
    ] {
        let a = send(&app, request(m, p, None)).await;
        assert_eq!(
            a.status,
            StatusCode::CREATED,
            "setup {m} {p}: {}",
            String::from_utf8_lossy(&a.body)
        );
    }

    let ops = operations(&doc);
    let mut failures = Vec::new();
    for (m, p) in in_run_order() {
        let a = send(&app, request(m, p, None)).await;
        let where_ = format!("{} {}", m.to_uppercase(), fill(p));
        if unrouted(&a) {
            failures.push(format!(
                "{where_}: the app has no such route (answered {})",
                a.status
            ));
            continue;
        }
        // A route missing from the spec is reported by the_spec_lists_exactly_the_routers_routes.
        let Some(op) = ops.iter().find(|o| o.method == m && o.path == p) else {
            continue;
        };
        for e in check_answer(&doc, op, &a, &statuses) {
            failures.push(format!("{where_}: {e}"));
        }
    }

    // The other way round: a method the router answers on a known path must be in ROUTES (and
    // so in the spec). HEAD is left out: axum answers it on every GET route by itself.
    let paths: BTreeSet<&str> = codemerge::http::ROUTES.iter().map(|(_, p)| *p).collect();
    for p in paths {
        for m in ["get", "put", "post", "delete", "patch", "options"] {
            if codemerge::http::ROUTES.contains(&(m, p)) {
                continue;
            }
            let a = send(&app, request(m, p, None)).await;
            if !unrouted(&a) {
                failures.push(format!(
                    "{} {p} answers {} but is not in ROUTES",
                    m.to_uppercase(),
                    a.status
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "the app and api/openapi.yaml disagree:\n  {}",
        failures.join("\n  ")
    );
}

#[tokio::test]
async fn documented_errors_come_with_the_error_shape_and_their_status() {
    // A few requests that must fail, checked against the operation's documented responses.
    let doc = spec();
    let statuses = error_statuses(&doc);
    let dir = tempfile::tempdir().unwrap();
    let app = app_in(dir.path(), Auth::default());
    let ops = operations(&doc);
    let op = |m: &str, p: &str| {
        ops.iter()
            .find(|o| o.method == m && o.path == p)
            .unwrap_or_else(|| panic!("{m} {p} is in the spec"))
    };
    let cases: Vec<(&str, &str, &str, Option<&str>, &str)> = vec![
        (
            "get",
            "/v1/codebooks/{name}",
            "/v1/codebooks/missing",
            None,
            "codebook_not_found",
        ),
        (
            "get",
            "/v1/codebooks/{name}",
            "/v1/codebooks/-bad",
            None,
            "invalid_name",
        ),
        (
            "put",
            "/v1/codebooks/{name}",
            "/v1/codebooks/c",
            Some(r#"{"lamda": 1}"#),
            "invalid_config",
        ),
        (
            "put",
            "/v1/codebooks/{name}",
            "/v1/codebooks/c",
            Some(r#"{"fingerprint_dim": 4}"#),
            "config_conflict",
        ),
        (
            "get",
            "/v1/codebooks/{name}/base",
            "/v1/codebooks/c/base",
            None,
            "base_not_found",
        ),
        (
            "get",
            "/v1/codebooks/{name}/entries",
            "/v1/codebooks/c/entries?limit=0",
            None,
            "invalid_parameter",
        ),
        (
            "get",
            "/v1/codebooks/{name}/entries/{seq}",
            "/v1/codebooks/c/entries/x",
            None,
            "invalid_request",
        ),
        (
            "get",
            "/v1/codebooks/{name}/entries/{seq}",
            "/v1/codebooks/c/entries/9",
            None,
            "entry_not_found",
        ),
        (
            "post",
            "/v1/codebooks/{name}/select",
            "/v1/codebooks/c/select",
            Some("{}"),
            "codebook_empty",
        ),
        (
            "post",
            "/v1/codebooks/{name}/select",
            "/v1/codebooks/c/select",
            Some(r#"{"strategy": "best"}"#),
            "unsupported_strategy",
        ),
        (
            "post",
            "/v1/codebooks/{name}/merge",
            "/v1/codebooks/c/merge",
            Some(r#"{"method": "ties"}"#),
            "base_required",
        ),
        (
            "post",
            "/v1/codebooks/{name}/merge",
            "/v1/codebooks/c/merge",
            Some(r#"{"method": "slerp"}"#),
            "unsupported_method",
        ),
        (
            "get",
            "/v1/codebooks/{name}/merged",
            "/v1/codebooks/c/merged?bogus=1",
            None,
            "invalid_parameter",
        ),
        (
            "get",
            "/v1/codebooks/{name}/leverage",
            "/v1/codebooks/c/leverage?k=0",
            None,
            "invalid_parameter",
        ),
    ];
    let create = send(
        &app,
        Request::builder()
            .method("PUT")
            .uri("/v1/codebooks/c")
            .body(Body::from(r#"{"fingerprint_dim": 3}"#))
            .unwrap(),
    )
    .await;
    assert_eq!(create.status, StatusCode::CREATED);
    let mut failures = Vec::new();
    for (m, template, uri, body, want) in cases {
        let mut r = Request::builder()
            .method(m.to_uppercase().as_str())
            .uri(uri);
        if body.is_some() {
            r = r.header("content-type", "application/json");
        }
        let a = send(
            &app,
            r.body(Body::from(body.unwrap_or("").to_string())).unwrap(),
        )
        .await;
        let got = error_code(&a);
        if got.as_deref() != Some(want) {
            failures.push(format!(
                "{m} {uri}: wanted `{want}`, got {} {:?}",
                a.status,
                String::from_utf8_lossy(&a.body)
            ));
            continue;
        }
        for e in check_answer(&doc, op(m, template), &a, &statuses) {
            failures.push(format!("{m} {uri}: {e}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Security: `x-codemerge-role` is what the app enforces.

fn token(token: &str, role: Role, codebooks: &[&str]) -> Token {
    Token {
        token: token.into(),
        role,
        codebooks: codebooks.iter().map(|s| s.to_string()).collect(),
    }
}

#[tokio::test]
async fn every_operations_documented_role_is_the_one_the_app_enforces() {
    let doc = spec();
    let dir = tempfile::tempdir().unwrap();
    let auth = Auth::new(vec![
        token("t-reader", Role::Reader, &["*"]),
        token("t-writer", Role::Writer, &["*"]),
        token("t-admin", Role::Admin, &["*"]),
        token("t-elsewhere", Role::Admin, &["other-*"]),
    ]);
    let app = app_in(dir.path(), auth);
    let rank = |r: &str| match r {
        "none" => 0,
        "reader" => 1,
        "writer" => 2,
        "admin" => 3,
        other => panic!("unknown x-codemerge-role `{other}`; use none, reader, writer or admin"),
    };
    let ops = operations(&doc);
    let mut failures = Vec::new();
    for (m, p) in in_run_order() {
        let Some(op) = ops.iter().find(|o| o.method == m && o.path == p) else {
            continue;
        };
        let where_ = format!("{} {}", m.to_uppercase(), p);
        let role = op
            .node
            .get("x-codemerge-role")
            .and_then(Node::str)
            .unwrap_or_else(|| panic!("{where_} has no x-codemerge-role"));
        let needed = rank(role);
        let open = op
            .node
            .get("security")
            .is_some_and(|s| matches!(s, Node::Scalar(v) if v == "[]"));
        if (needed == 0) != open {
            failures.push(format!(
                "{where_}: x-codemerge-role `{role}` but `security: []` is {}",
                if open { "set" } else { "not set" }
            ));
        }
        for (tok, have) in [
            (None, 0),
            (Some("t-reader"), 1),
            (Some("t-writer"), 2),
            (Some("t-admin"), 3),
        ] {
            let s = send(&app, request(m, p, tok)).await.status;
            let want_refusal = match (tok, needed) {
                (_, 0) => None,
                (None, _) => Some(StatusCode::UNAUTHORIZED),
                (Some(_), n) if have < n => Some(StatusCode::FORBIDDEN),
                _ => None,
            };
            let refused = s == StatusCode::UNAUTHORIZED || s == StatusCode::FORBIDDEN;
            match want_refusal {
                Some(w) if s != w => {
                    failures.push(format!("{where_} with {tok:?}: wanted {w}, got {s}"))
                }
                None if refused => failures.push(format!(
                    "{where_} with {tok:?}: refused with {s}, but the role is `{role}`"
                )),
                _ => {}
            }
        }
        if p.contains("{name}") {
            let s = send(&app, request(m, p, Some("t-elsewhere"))).await.status;
            if s != StatusCode::FORBIDDEN {
                failures.push(format!(
                    "{where_} with a token for other codebooks: wanted 403, got {s}"
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "roles in api/openapi.yaml vs the app:\n  {}",
        failures.join("\n  ")
    );
}

// ---------------------------------------------------------------------------------------------
// (4): the error codes of src/http/*.rs are the spec's, with the same statuses.

/// The arguments of a call whose `(` is just before `text`, split at top-level commas.
fn call_args(text: &str) -> Vec<String> {
    let (mut args, mut cur, mut depth, mut in_str, mut esc) =
        (Vec::new(), String::new(), 0i32, false, false);
    for c in text.chars() {
        if in_str {
            cur.push(c);
            match (esc, c) {
                (true, _) => esc = false,
                (false, '\\') => esc = true,
                (false, '"') => in_str = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => {
                in_str = true;
                cur.push(c);
            }
            '(' | '[' | '{' => {
                depth += 1;
                cur.push(c);
            }
            ')' | ']' | '}' if depth == 0 => break,
            ')' | ']' | '}' => {
                depth -= 1;
                cur.push(c);
            }
            ',' if depth == 0 => args.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    args.push(cur);
    args.into_iter().map(|a| a.trim().to_string()).collect()
}

fn literal(arg: &str) -> Option<String> {
    let s = arg.strip_prefix('"')?.strip_suffix('"')?;
    (!s.contains('"')).then(|| s.to_string())
}

fn status_of_constant(expr: &str) -> Option<u16> {
    let name = expr.rsplit("::").next()?;
    Some(match name {
        "BAD_REQUEST" => 400,
        "UNAUTHORIZED" => 401,
        "FORBIDDEN" => 403,
        "NOT_FOUND" => 404,
        "METHOD_NOT_ALLOWED" => 405,
        "CONFLICT" => 409,
        "PAYLOAD_TOO_LARGE" => 413,
        "UNSUPPORTED_MEDIA_TYPE" => 415,
        "UNPROCESSABLE_ENTITY" => 422,
        "TOO_MANY_REQUESTS" => 429,
        "INTERNAL_SERVER_ERROR" => 500,
        "SERVICE_UNAVAILABLE" => 503,
        "INSUFFICIENT_STORAGE" => 507,
        _ => return None,
    })
}

/// (code, status if known) for every error code a source file produces: the `(S::..., "code")`
/// arms of error.rs, `ApiError::new(status, "code", ...)`, and the helpers that take a code
/// (`ApiError::unprocessable("code", ...)` and `parse_json(body, "code")`, both 422).
fn codes_in(src: &str) -> Vec<(String, Option<u16>)> {
    let mut out = Vec::new();
    // (pattern, index of the code argument, index of the status argument or a fixed status)
    let patterns: [(&str, usize, Result<usize, u16>); 4] = [
        ("(S::", 1, Ok(0)),
        ("ApiError::new(", 1, Ok(0)),
        ("unprocessable(", 0, Err(422)),
        ("parse_json(", 1, Err(422)),
    ];
    for (pat, code_at, status_at) in patterns {
        for (i, _) in src.match_indices(pat) {
            let start = i + pat.len() - if pat == "(S::" { 3 } else { 0 };
            let args = call_args(&src[start..]);
            let Some(code) = args.get(code_at).and_then(|a| literal(a)) else {
                continue;
            };
            let status = match status_at {
                Ok(j) => args.get(j).and_then(|a| status_of_constant(a)),
                Err(s) => Some(s),
            };
            out.push((code, status));
        }
    }
    out
}

#[test]
fn the_error_codes_of_the_code_and_of_the_spec_are_the_same() {
    let doc = spec();
    let documented = error_statuses(&doc);
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/src/http");
    let mut found: BTreeMap<String, (Option<u16>, String)> = BTreeMap::new();
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .expect("src/http is readable")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "rs"))
        .collect();
    files.sort();
    for f in &files {
        let src = std::fs::read_to_string(f).unwrap();
        let file = f.file_name().unwrap().to_string_lossy().to_string();
        for (code, status) in codes_in(&src) {
            assert!(
                !code.is_empty() && code.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'),
                "{file}: error code `{code}` is not snake_case"
            );
            let e = found.entry(code.clone()).or_insert((status, file.clone()));
            if let (Some(a), Some(b)) = (e.0, status) {
                assert_eq!(
                    a, b,
                    "error code `{code}` comes with two statuses ({} and {file})",
                    e.1
                );
            }
            e.0 = e.0.or(status);
        }
    }
    // The extractor must find the mapping of error.rs, or this test would pass on nothing.
    let from_error_rs: BTreeSet<String> = codes_in(ERROR_RS).into_iter().map(|(c, _)| c).collect();
    for must in [
        "codebook_not_found",
        "invalid_request",
        "internal",
        "insufficient_storage",
    ] {
        assert!(
            from_error_rs.contains(must),
            "the extractor found no `{must}` in src/http/error.rs: {from_error_rs:?}"
        );
    }

    let in_code: BTreeSet<&String> = found.keys().collect();
    let in_spec: BTreeSet<&String> = documented.keys().collect();
    let undocumented: Vec<_> = in_code.difference(&in_spec).collect();
    let unused: Vec<_> = in_spec.difference(&in_code).collect();
    assert!(
        undocumented.is_empty() && unused.is_empty(),
        "error codes disagree.\n  produced by src/http, missing from ErrorCode in api/openapi.yaml: {undocumented:?}\n  in the spec, produced nowhere: {unused:?}"
    );
    for (code, (status, file)) in &found {
        if let Some(s) = status {
            assert_eq!(
                Some(s),
                documented.get(code),
                "`{code}` ({file}) comes with {s}; x-codemerge-status says otherwise"
            );
        }
    }
}

#[test]
fn the_yaml_reader_refuses_what_it_cannot_read() {
    assert!(
        parse_yaml("a:\n  b: 1\n   c: 2\n").is_err(),
        "odd indentation"
    );
    assert!(
        parse_yaml("a:\n- b\n").is_err(),
        "a sequence not indented under its key"
    );
    assert!(
        parse_yaml("a: one\n  two\n").is_err(),
        "a plain scalar continued on the next line"
    );
    assert!(parse_yaml("a: 1\na: 2\n").is_err(), "a repeated key");
    assert!(
        parse_yaml("a: [1,\n  2]\n").is_err(),
        "a multi-line flow collection"
    );
    let n = parse_yaml("p:\n  /x:\n    get:\n      operationId: get_x\n      tags:\n        - t\n      d: >-\n        one\n        two\n  '/y':\n    - name: a\n      in: path\n").unwrap();
    assert_eq!(
        n.get("p")
            .unwrap()
            .get("/x")
            .unwrap()
            .get("get")
            .unwrap()
            .get("operationId")
            .unwrap()
            .str(),
        Some("get_x")
    );
    assert_eq!(
        n.get("p")
            .unwrap()
            .get("/x")
            .unwrap()
            .get("get")
            .unwrap()
            .get("d")
            .unwrap()
            .str(),
        Some("one two")
    );
    assert_eq!(
        n.get("p").unwrap().get("/y").unwrap().items()[0]
            .get("in")
            .unwrap()
            .str(),
        Some("path")
    );
}
