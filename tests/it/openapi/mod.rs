//! Keeps `api/openapi.yaml` and the router in step (api/README.md says what is checked and
//! why):
//! - `routes`: the same (method, path) set as `codemerge::http::ROUTES`, unique snake_case
//!   operation ids, declared path parameters, a documented success for every operation;
//! - `answers`: every route answering in the real app with a status, headers and (for JSON) a
//!   body that the file documents, and bad requests with their documented error;
//! - `roles`: the roles of `x-codemerge-role` enforced as written;
//! - `error_codes`: the same error codes, with the same statuses, as `src/http` produces.
//!
//! `doc` reads the file (a YAML crate, straight into `serde_json::Value`), `app` makes the
//! requests and `schema` checks an answer against its operation.

mod answers;
mod app;
mod doc;
mod error_codes;
mod roles;
mod routes;
mod schema;
