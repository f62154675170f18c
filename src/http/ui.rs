//! The operators' dashboard at `/ui`: one page, its script and its stylesheet, embedded in the
//! binary at build time (no separate server, nothing fetched from elsewhere). The page reads
//! only the JSON API and `/metrics`, with the bearer token the operator types in, so it can do
//! nothing the token could not; the assets themselves are public (like `/healthz`) so the page
//! can load and ask for the token. Not API: kept out of `ROUTES` and api/openapi.yaml (see
//! api/README.md).

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

use super::AppState;

/// (path, content type, body) of every asset.
const ASSETS: &[(&str, &str, &str)] = &[
    (
        "/ui",
        "text/html; charset=utf-8",
        include_str!("ui/index.html"),
    ),
    (
        "/ui/app.js",
        "text/javascript; charset=utf-8",
        include_str!("ui/app.js"),
    ),
    (
        "/ui/style.css",
        "text/css; charset=utf-8",
        include_str!("ui/style.css"),
    ),
];

/// The browser is told what the assets keep to: scripts, styles and requests from this origin
/// only, no framing.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Whether `path` is one of the dashboard's assets, which need no token.
pub fn is_asset(path: &str) -> bool {
    ASSETS.iter().any(|(p, _, _)| *p == path)
}

/// The routes of every asset, merged into the app's router.
pub fn routes() -> Router<AppState> {
    ASSETS
        .iter()
        .fold(Router::new(), |router, &(path, content_type, body)| {
            router.route(
                path,
                get(move || async move {
                    (
                        [
                            (header::CONTENT_TYPE, content_type),
                            (header::CONTENT_SECURITY_POLICY, CSP),
                            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
                            (header::CACHE_CONTROL, "no-cache"),
                        ],
                        body,
                    )
                        .into_response()
                }),
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The SVG namespace is a name, not a fetch: app.js creates the plot's elements in it.
    const SVG_NAMESPACE: &str = "http://www.w3.org/2000/svg";

    #[test]
    fn the_assets_name_no_other_server() {
        for (path, content_type, body) in ASSETS {
            let text = body.replace(SVG_NAMESPACE, "").to_ascii_lowercase();
            // `url(` in a stylesheet (in the script, `URL.createObjectURL(` makes a blob URL).
            let css_url = content_type.starts_with("text/css").then_some("url(");
            let named: Vec<&str> = ["http:", "https:", "@import", "src=\"//", "href=\"//"]
                .into_iter()
                .chain(css_url)
                .filter(|u| text.contains(u))
                .collect();
            assert!(named.is_empty(), "{path} names {named:?}");
        }
    }

    #[test]
    fn the_page_loads_only_the_embedded_assets() {
        let (_, _, page) = ASSETS[0];
        let links: Vec<&str> = ["src=\"", "href=\""]
            .into_iter()
            .flat_map(|attr| page.split(attr).skip(1))
            .filter_map(|rest| rest.split('"').next())
            .filter(|link| !link.starts_with('#'))
            .collect();
        assert_eq!(links.len(), 2, "{links:?}");
        for link in links {
            assert!(is_asset(link), "index.html loads {link}, not an asset");
        }
    }
}
