//! `/api/datasets`: the datasets the service serves, and any of their maps as a PNG.

use axum::extract::State;
use axum::response::Response;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{json_bytes, png};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::ApiPath;
use super::params::{DatasetName, SplitName};
use super::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(list_datasets)).routes(routes!(dataset_image))
}

#[derive(Serialize, ToSchema)]
pub struct DatasetInfo {
    pub name: DatasetName,
    pub description: String,
    pub classes: Vec<String>,
    pub map_size: [usize; 2],
    pub channels: usize,
    pub train: usize,
    pub test: usize,
}

#[utoipa::path(get, path = "/api/datasets", tag = "datasets", responses((status = 200, body = [DatasetInfo]), (status = 401, body = ErrorBody)))]
pub async fn list_datasets(State(s): State<AppState>) -> ApiResult<Response> {
    s.blocking(|s| {
        let mut out = Vec::new();
        for name in DatasetName::ALL {
            let (Ok(train), Ok(test)) = (
                s.dataset(name.as_str(), SplitName::Train.into()),
                s.dataset(name.as_str(), SplitName::Test.into()),
            ) else {
                continue;
            };
            let (w, h) = test.map_size();
            out.push(DatasetInfo {
                name,
                description: name.description().into(),
                classes: test.class_names().to_vec(),
                map_size: [w, h],
                channels: test.channels(),
                train: train.len(),
                test: test.len(),
            });
        }
        json_bytes(&out)
    })
    .await
}

#[utoipa::path(get, path = "/api/datasets/{name}/{split}/{file}", tag = "datasets",
    params(("name" = DatasetName, Path), ("split" = SplitName, Path), ("file" = String, Path, description = "INDEX.png", pattern = "^[0-9]{1,9}\\.png$")),
    responses(
        (status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = ErrorBody),
        (status = 404, description = "no such dataset, split or index", body = ErrorBody)))]
pub async fn dataset_image(
    State(s): State<AppState>,
    ApiPath((name, split, file)): ApiPath<(DatasetName, SplitName, String)>,
) -> ApiResult<Response> {
    let index: usize = file
        .strip_suffix(".png")
        .filter(|i| !i.is_empty() && i.len() <= 9 && i.bytes().all(|b| b.is_ascii_digit()))
        .and_then(|i| i.parse().ok())
        .ok_or_else(|| ApiError::NotFound("expected INDEX.png".into()))?;
    s.blocking(move |s| {
        let ds = s
            .dataset(name.as_str(), split.into())
            .map_err(|e| ApiError::NotFound(e.to_string()))?;
        let sample = ds.get(index).map_err(|e| ApiError::NotFound(e.to_string()))?;
        Ok(png(sample.image.to_png()))
    })
    .await
}
