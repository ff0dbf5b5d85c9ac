//! The racing-line workbench (issue 11): a single page and its ES modules, embedded in the
//! binary and served by `raceline serve` at `/` and `/workbench/{asset}`. It talks to the
//! service only through the public REST API (`/openapi.json` for the form, `/v1/optimize`,
//! `/v1/evaluate`), so nothing it shows is computed twice. No build step: the files under
//! `src/server/workbench/` are served as they are, with a content security policy that lets the
//! page load nothing from any other origin.

/// One embedded file.
#[derive(Debug)]
pub struct Asset {
    /// The name after `/workbench/`.
    pub name: &'static str,
    /// Its `Content-Type`.
    pub content_type: &'static str,
    /// Its bytes.
    pub body: &'static str,
}

/// The page itself, served at `/`.
pub const PAGE: &str = include_str!("workbench/index.html");

/// Every file the page loads, served at `/workbench/{name}`.
pub const ASSETS: &[Asset] = &[
    Asset {
        name: "app.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("workbench/app.js"),
    },
    Asset {
        name: "plot.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("workbench/plot.js"),
    },
    Asset {
        name: "style.css",
        content_type: "text/css; charset=utf-8",
        body: include_str!("workbench/style.css"),
    },
];

/// The content security policy of the page: scripts, styles, images and requests from this
/// origin only (and `data:`/`blob:` images and downloads the page makes itself).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' data: blob:; \
     connect-src 'self'; script-src 'self'; style-src 'self'; object-src 'none'; \
     base-uri 'none'; frame-ancestors 'none'";

/// The asset called `name`.
pub fn asset(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

/// The asset names, for the API document.
pub fn names() -> Vec<&'static str> {
    ASSETS.iter().map(|a| a.name).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_the_page_loads_is_embedded() {
        let mut referenced = Vec::new();
        for text in std::iter::once(PAGE).chain(ASSETS.iter().map(|a| a.body)) {
            for part in text
                .split("/workbench/")
                .skip(1)
                .chain(text.split("./").skip(1))
            {
                let name: String = part
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '.' || *c == '_')
                    .collect();
                if name.ends_with(".js") || name.ends_with(".css") {
                    referenced.push(name);
                }
            }
        }
        assert!(referenced.len() >= 2, "{referenced:?}");
        for name in referenced {
            assert!(
                asset(&name).is_some(),
                "{name} is referenced but not embedded"
            );
        }
    }

    #[test]
    fn nothing_is_loaded_from_another_origin() {
        for text in std::iter::once(PAGE).chain(ASSETS.iter().map(|a| a.body)) {
            // the SVG namespace is a name, not an address
            let text = text.replace("\"http://www.w3.org/2000/svg\"", "");
            for scheme in ["http://", "https://", "//cdn", "@import"] {
                assert!(!text.contains(scheme), "an asset refers to {scheme}");
            }
        }
    }
}
