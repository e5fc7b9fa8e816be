//! The OpenAPI 3 document: what the handlers' annotations say, the bearer scheme where a
//! token is required, and — built per request, so it is always the server's present —
//! the names it takes: `model`, `compare` and `central` as enums of the models it serves,
//! `dataset` as an enum of the datasets it has (built-in and uploaded).

use serde_json::{Value, json};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};

use super::params::DatasetName;
use super::state::AppState;
use crate::brain::ModelKind;

/// The document of the handlers, with the bearer scheme; `token_required` puts it on every
/// operation but the public ones.
pub fn with_bearer(mut doc: utoipa::openapi::OpenApi, token_required: bool) -> utoipa::openapi::OpenApi {
    let components = doc.components.get_or_insert_with(Default::default);
    components.add_security_scheme(
        "bearer",
        SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
    );
    if token_required {
        for (path, item) in doc.paths.paths.iter_mut() {
            if path == "/api/health" {
                continue;
            }
            let operations = [&mut item.get, &mut item.post, &mut item.delete, &mut item.put, &mut item.patch];
            for op in operations.into_iter().flatten() {
                op.security = Some(vec![SecurityRequirement::new("bearer", Vec::<String>::new())]);
            }
        }
    }
    doc
}

/// What names the server takes right now.
struct Names {
    teams: Vec<String>,
    centrals: Vec<String>,
    datasets: Vec<String>,
}

fn names(s: &AppState) -> Names {
    let models = s.models();
    let of = |kind: ModelKind| models.values().filter(|m| m.card.kind == kind).map(|m| m.name.clone()).collect();
    let mut datasets: Vec<String> = DatasetName::ALL.iter().map(|d| d.as_str().to_string()).collect();
    datasets.extend(s.store.datasets().unwrap_or_default().into_iter().map(|(name, _, _)| name));
    Names {
        teams: of(ModelKind::Team),
        centrals: of(ModelKind::Central),
        datasets,
    }
}

/// Restricts a string property (or an array's items) to `values`; a property that takes
/// none is left as it is (the server answers what is missing).
fn restrict(schema: &mut Value, property: &str, values: &[String]) {
    let Some(p) = schema.pointer_mut(&format!("/properties/{property}")) else {
        return;
    };
    if values.is_empty() {
        return;
    }
    let target = if p.get("items").is_some() { &mut p["items"] } else { p };
    if let Some(obj) = target.as_object_mut() {
        obj.remove("pattern");
        obj.insert("enum".into(), json!(values));
    }
}

/// `base` (the annotations' document as JSON) with the names the server takes now.
pub fn document_now(base: &Value, s: &AppState) -> Value {
    let names = names(s);
    let mut doc = base.clone();
    let restrictions: [(&str, &str, &[String]); 6] = [
        ("MissionRequest", "model", &names.teams),
        ("MissionRequest", "dataset", &names.datasets),
        ("EvaluationRequest", "model", &names.teams),
        ("EvaluationRequest", "compare", &names.teams),
        ("EvaluationRequest", "central", &names.centrals),
        ("EvaluationRequest", "dataset", &names.datasets),
    ];
    for (schema, property, values) in restrictions {
        if let Some(obj) = doc.pointer_mut(&format!("/components/schemas/{schema}")) {
            restrict(obj, property, values);
        }
    }
    if let Some(obj) = doc.pointer_mut("/components/schemas/TrainingRequest") {
        restrict(obj, "dataset", &names.datasets);
    }
    doc
}
