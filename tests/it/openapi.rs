//! The OpenAPI document (`GET /openapi.json`) against the code it describes, on a real
//! listener: every route and method the router serves is in it, every `Params::FIELDS` field
//! is in its component with the code's bound, choices and default, the query parameters are
//! the schema's, real answers conform to their response schemas, and `/docs` is offline.
//! (CI also validates the document with openapi-spec-validator and runs schemathesis against
//! it: `.ci/schemathesis.sh`.)

use raceline::options::EvaluateParams;
use raceline::schema::{text_name, Kind, Params};
use raceline::server::input::query_fields;
use raceline::server::rest::ROUTES;
use raceline::{OptionsParams, VehicleParams};
use serde_json::{json, Value};

use super::harness::{config, get, post_json, request, start, track_json};

async fn served_document(addr: std::net::SocketAddr) -> Value {
    let reply = get(addr, "/openapi.json").await;
    assert_eq!(reply.status, 200);
    assert_eq!(reply.headers["content-type"], "application/json");
    reply.json()
}

#[tokio::test]
async fn every_route_and_method_the_router_serves_is_in_the_document() {
    let server = start(config(1, 2)).await;
    let doc = served_document(server.http).await;
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().unwrap();
    assert_eq!(paths.len(), ROUTES.len(), "paths: {:?}", paths.keys());
    for route in ROUTES {
        let item = paths
            .get(route.path)
            .unwrap_or_else(|| panic!("{} missing", route.path));
        let mut documented: Vec<String> = item.as_object().unwrap().keys().cloned().collect();
        let mut served: Vec<String> = route.methods.iter().map(|m| m.to_lowercase()).collect();
        documented.sort();
        served.sort();
        assert_eq!(documented, served, "{}", route.path);
        // the table is what the router serves: each listed method reaches a handler, and
        // another one is a 405 naming the listed ones (a path parameter takes the first value
        // the document lists for it)
        let path = concrete_path(route.path, item);
        for method in route.methods {
            let reply = request(
                server.http,
                method,
                &path,
                "application/json",
                b"{}".to_vec(),
            )
            .await;
            assert!(
                reply.status != 404 && reply.status != 405,
                "{method} {}: {}",
                route.path,
                reply.status
            );
        }
        let reply = request(server.http, "DELETE", &path, "application/json", Vec::new()).await;
        assert_eq!(reply.status, 405, "DELETE {}", route.path);
        assert_eq!(reply.headers["allow"], route.methods.join(", "));
        assert_eq!(reply.json()["error"]["code"], "method_not_allowed");
    }
    server.stop().await;
}

/// `path` with each `{name}` replaced by the first value the document's operations list for
/// that path parameter.
fn concrete_path(path: &str, item: &Value) -> String {
    let mut out = path.to_string();
    for op in item.as_object().unwrap().values() {
        for p in op["parameters"].as_array().into_iter().flatten() {
            if p["in"] == "path" {
                let name = p["name"].as_str().unwrap();
                let value = p["schema"]["enum"][0].as_str().unwrap();
                out = out.replace(&format!("{{{name}}}"), value);
            }
        }
    }
    out
}

/// Check every field of `P` in component `name`: type, bound, choices, default, doc.
fn check_component<P: Params>(doc: &Value, name: &str) {
    let component = &doc["components"]["schemas"][name];
    assert_eq!(component["additionalProperties"], false, "{name}");
    let properties = component["properties"].as_object().unwrap();
    let defaults = P::defaults();
    for field in P::FIELDS {
        let p = &properties
            .get(field.name)
            .unwrap_or_else(|| panic!("{name}.{} missing", field.name));
        assert!(
            p["description"]
                .as_str()
                .unwrap()
                .starts_with(&field.text()),
            "{name}.{}",
            field.name
        );
        match &field.kind {
            Kind::Number { range, .. } => {
                assert_eq!(p["type"], "number", "{name}.{}", field.name);
                if let Some(r) = range {
                    assert_eq!(p["minimum"].as_f64(), Some(*r.start()), "{}", field.name);
                    assert_eq!(p["maximum"].as_f64(), Some(*r.end()), "{}", field.name);
                }
            }
            Kind::Count { range } => {
                assert_eq!(p["type"], "integer", "{name}.{}", field.name);
                assert_eq!(p["minimum"].as_u64(), Some(*range.start() as u64));
                assert_eq!(p["maximum"].as_u64(), Some(*range.end() as u64));
            }
            Kind::Choice(names) => {
                assert_eq!(p["type"], "string");
                assert_eq!(p["enum"], json!(names), "{name}.{}", field.name);
            }
            Kind::Section => assert_eq!(p["$ref"], "#/components/schemas/Section"),
            Kind::Limits { .. } => {
                assert_eq!(p["items"]["$ref"], "#/components/schemas/LimitOverride")
            }
            Kind::Spline => assert_eq!(p["$ref"], "#/components/schemas/SplineDoc"),
        }
        match defaults.get(field.name) {
            Some(Value::Null) | None => assert!(p.get("default").is_none(), "{}", field.name),
            Some(d) if p.get("$ref").is_none() => {
                assert_eq!(&p["default"], d, "{name}.{}", field.name)
            }
            Some(_) => {}
        }
    }
    let extra: Vec<&String> = properties
        .keys()
        .filter(|k| P::field(k).is_none() && *k != "include")
        .collect();
    assert!(
        extra.is_empty(),
        "{name} documents unknown fields {extra:?}"
    );
}

#[tokio::test]
async fn every_schema_field_is_in_its_component_with_the_codes_bound_and_default() {
    let server = start(config(1, 2)).await;
    let doc = served_document(server.http).await;
    check_component::<VehicleParams>(&doc, "Vehicle");
    check_component::<OptionsParams>(&doc, "Options");
    check_component::<EvaluateParams>(&doc, "EvaluateOptions");
    // the query parameters of the CSV and GET forms are the schema's query fields
    for (path, method) in [("/v1/optimize", "get"), ("/v1/optimize", "post")] {
        let names: Vec<&str> = doc["paths"][path][method]["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["name"].as_str().unwrap())
            .collect();
        let mut expected: Vec<&str> = vec!["include", "format", "view"];
        expected.extend(query_fields().map(text_name));
        expected.push("closed");
        assert_eq!(names, expected, "{method} {path}");
    }
    server.stop().await;
}

/// A minimal JSON Schema check of the keywords the document uses; the error names the path.
fn conforms(doc: &Value, schema: &Value, value: &Value, at: &str) -> Result<(), String> {
    if let Some(r) = schema["$ref"].as_str() {
        let name = r.trim_start_matches("#/components/schemas/");
        return conforms(doc, &doc["components"]["schemas"][name], value, at);
    }
    if let Some(options) = schema["oneOf"].as_array() {
        let matching = options
            .iter()
            .filter(|s| conforms(doc, s, value, at).is_ok())
            .count();
        if matching != 1 {
            return Err(format!("{at}: {matching} of oneOf match"));
        }
    }
    let types: Vec<&str> = match &schema["type"] {
        Value::String(t) => vec![t.as_str()],
        Value::Array(ts) => ts.iter().filter_map(Value::as_str).collect(),
        _ => Vec::new(),
    };
    let type_ok = |t: &str| match t {
        "object" => value.is_object(),
        "array" => value.is_array(),
        "string" => value.is_string(),
        "boolean" => value.is_boolean(),
        "null" => value.is_null(),
        "number" => value.is_number(),
        "integer" => value.is_u64() || value.is_i64(),
        _ => false,
    };
    if !types.is_empty() && !types.iter().any(|t| type_ok(t)) {
        return Err(format!("{at}: {value} is not {types:?}"));
    }
    if let Some(names) = schema["enum"].as_array() {
        if !names.contains(value) {
            return Err(format!("{at}: {value} not in {names:?}"));
        }
    }
    if let (Some(min), Some(v)) = (schema["minimum"].as_f64(), value.as_f64()) {
        if v < min {
            return Err(format!("{at}: {v} < {min}"));
        }
    }
    if let (Some(items), Some(values)) = (schema.get("items"), value.as_array()) {
        for (i, v) in values.iter().enumerate() {
            conforms(doc, items, v, &format!("{at}[{i}]"))?;
        }
    }
    if let Some(object) = value.as_object() {
        let properties = schema["properties"].as_object();
        for name in schema["required"].as_array().into_iter().flatten() {
            let name = name.as_str().unwrap();
            if !object.contains_key(name) {
                return Err(format!("{at}.{name}: required, missing"));
            }
        }
        for (k, v) in object {
            match properties.and_then(|p| p.get(k)) {
                Some(s) => conforms(doc, s, v, &format!("{at}.{k}"))?,
                // the answers are the documented ones exactly: an undocumented member is drift
                None if properties.is_some() => return Err(format!("{at}.{k}: not documented")),
                None => {}
            }
        }
    }
    Ok(())
}

fn response_schema<'a>(doc: &'a Value, path: &str, method: &str, status: u16) -> &'a Value {
    &doc["paths"][path][method]["responses"][status.to_string()]["content"]["application/json"]
        ["schema"]
}

#[tokio::test]
async fn real_answers_conform_to_their_documented_schemas() {
    let server = start(config(1, 2)).await;
    let doc = served_document(server.http).await;
    let check = |path: &str, method: &str, status: u16, body: &Value| {
        let schema = response_schema(&doc, path, method, status);
        assert!(!schema.is_null(), "{method} {path} {status} undocumented");
        conforms(&doc, schema, body, "$")
            .unwrap_or_else(|e| panic!("{method} {path} {status}: {e}"));
    };
    let points: Vec<[f64; 4]> = (0..40)
        .map(|i| {
            let a = i as f64 / 40.0 * std::f64::consts::TAU;
            [60.0 * a.cos(), 60.0 * a.sin(), 5.0, 5.0]
        })
        .collect();
    let options = json!({ "step_m": 5.0, "control_points": 16, "iterations": 2 });
    let optimize = json!({ "track": track_json(&points), "options": options });
    let reply = post_json(server.http, "/v1/optimize", &optimize).await;
    assert_eq!(reply.status, 200);
    check("/v1/optimize", "post", 200, &reply.json());
    // and with every part, the ones only `include` names among them
    let every = raceline::server::service::OPTIMIZE_PARTS.join(",");
    let reply = post_json(
        server.http,
        &format!("/v1/optimize?include={every}"),
        &optimize,
    )
    .await;
    assert_eq!(reply.status, 200);
    let whole = reply.json();
    assert!(whole["track"].is_object() && whole["reference_path"].is_object());
    check("/v1/optimize", "post", 200, &whole);
    // a lap-time answer: its starts, and its refinement left out (32 control points on 75
    // stations)
    let lap_time = json!({ "track": track_json(&points), "options": {
        "step_m": 5.0, "control_points": 16, "iterations": 2, "objective": "lap_time",
        "lap_time_iterations": 2, "lap_time_refine_iterations": 2,
    } });
    let reply = post_json(server.http, "/v1/optimize", &lap_time).await;
    reply.assert_ok();
    let lap = reply.json();
    assert!(
        lap["solver"]["lap_time_refine_left_out"].is_object(),
        "{lap}"
    );
    assert!(!lap["solver"]["lap_time_starts"]
        .as_array()
        .unwrap()
        .is_empty());
    check("/v1/optimize", "post", 200, &lap);

    let line: Vec<Value> = points
        .iter()
        .map(|p| json!({ "x_m": p[0], "y_m": p[1] }))
        .collect();
    let evaluate = json!({ "line": { "points": line }, "track": track_json(&points) });
    let reply = post_json(server.http, "/v1/evaluate", &evaluate).await;
    assert_eq!(reply.status, 200);
    check("/v1/evaluate", "post", 200, &reply.json());
    // without a track the edge distances are null, which the schema allows
    let reply = post_json(
        server.http,
        "/v1/evaluate",
        &json!({ "line": evaluate["line"] }),
    )
    .await;
    assert_eq!(reply.status, 200);
    check("/v1/evaluate", "post", 200, &reply.json());

    let reply = post_json(server.http, "/v1/optimize", &json!({ "track": {} })).await;
    assert_eq!(reply.status, 400);
    check("/v1/optimize", "post", 400, &reply.json());

    // a sweep's lines, one with a result and one with an error (a car wider than the track)
    let sweep = json!({
        "track": track_json(&points),
        "options": options,
        "vary": { "vehicle_width_m": [2.0, 12.0] },
    });
    let reply = post_json(server.http, "/v1/sweep", &sweep).await;
    assert_eq!(reply.status, 200);
    let line_schema = &doc["paths"]["/v1/sweep"]["post"]["responses"]["200"]["content"]
        ["application/x-ndjson"]["schema"];
    assert!(!line_schema.is_null(), "the sweep's lines are undocumented");
    let lines: Vec<Value> = String::from_utf8_lossy(&reply.body)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert!(lines[0].get("result").is_some() && lines[1].get("error").is_some());
    for (i, line) in lines.iter().enumerate() {
        conforms(&doc, line_schema, line, &format!("line {i}"))
            .unwrap_or_else(|e| panic!("POST /v1/sweep 200: {e}"));
    }
    // exactly one of a result and an error
    let mut both = lines[0].clone();
    both["error"] = lines[1]["error"].clone();
    assert!(conforms(&doc, line_schema, &both, "$").is_err());

    for path in ["/healthz", "/readyz"] {
        let reply = get(server.http, path).await;
        assert_eq!(reply.status, 200);
        check(path, "get", 200, &reply.json());
    }
    // and the request bodies the document describes are the ones the service takes
    let request_schema = |op: &str| json!({ "$ref": format!("#/components/schemas/{op}") });
    conforms(&doc, &request_schema("OptimizeRequest"), &optimize, "$").unwrap();
    conforms(&doc, &request_schema("EvaluateRequest"), &evaluate, "$").unwrap();
    server.stop().await;
}

#[tokio::test]
async fn docs_page_renders_the_served_document_without_external_assets() {
    let server = start(config(1, 2)).await;
    let reply = get(server.http, "/docs").await;
    assert_eq!(reply.status, 200);
    assert!(reply.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let page = String::from_utf8(reply.body.to_vec()).unwrap();
    assert!(page.contains("fetch(\"/openapi.json\")"));
    for external in ["http://", "https://", "src=", "<link"] {
        assert!(!page.contains(external), "the page loads {external}…");
    }
    server.stop().await;
}

#[tokio::test]
async fn the_documents_request_examples_are_answered_with_conforming_documents() {
    let server = start(config(1, 2)).await;
    let doc = served_document(server.http).await;
    for (path, content_type, status_schema) in [
        ("/v1/optimize", "text/csv", "OptimizeDocument"),
        ("/v1/evaluate", "application/json", "EvaluateDocument"),
    ] {
        let example =
            &doc["paths"][path]["post"]["requestBody"]["content"][content_type]["example"];
        let body = match example {
            Value::String(text) => text.clone().into_bytes(),
            other => serde_json::to_vec(other).unwrap(),
        };
        let reply = request(server.http, "POST", path, content_type, body).await;
        assert_eq!(reply.status, 200, "{path} {content_type}: {:?}", reply.body);
        let schema = json!({ "$ref": format!("#/components/schemas/{status_schema}") });
        conforms(&doc, &schema, &reply.json(), "$")
            .unwrap_or_else(|e| panic!("{path} {content_type}: {e}"));
    }
    server.stop().await;
}
