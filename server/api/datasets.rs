//! `/api/datasets`: the built-in datasets and the uploaded ones (ImageFolder zips, checked
//! whole before anything is kept — see `world::upload`), any of their maps as a PNG, and
//! deleting an uploaded one.

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, Request, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{checked_name, json_bytes, png};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiPath, ApiQuery, content_type};
use super::params::{DatasetName, SplitName};
use super::state::AppState;
use crate::world::upload::{DatasetSummary, UploadError, unpack_dataset};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        // The zip's own limit is a setting, applied by `ZipBody`.
        .routes(routes!(list_datasets, upload_dataset))
        .layer(DefaultBodyLimit::disable())
        .routes(routes!(delete_dataset))
        .routes(routes!(dataset_image))
}

#[derive(Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum DatasetOrigin {
    BuiltIn,
    Uploaded,
}

#[derive(Serialize, ToSchema)]
pub struct DatasetInfo {
    pub name: String,
    pub origin: DatasetOrigin,
    pub description: String,
    pub classes: Vec<String>,
    pub map_size: [usize; 2],
    pub channels: usize,
    pub train: usize,
    pub test: usize,
    /// Uploaded datasets: images per class in the upload's train (or only) part.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_counts: Option<Vec<usize>>,
    /// The first training map, as a PNG.
    pub preview_url: String,
}

fn info(s: &AppState, name: &str, origin: DatasetOrigin, description: String, counts: Option<Vec<usize>>) -> Option<DatasetInfo> {
    let (Ok(train), Ok(test)) = (s.dataset(name, SplitName::Train.into()), s.dataset(name, SplitName::Test.into())) else {
        return None;
    };
    let (w, h) = test.map_size();
    Some(DatasetInfo {
        name: name.to_string(),
        origin,
        description,
        classes: test.class_names().to_vec(),
        map_size: [w, h],
        channels: test.channels(),
        train: train.len(),
        test: test.len(),
        train_counts: counts,
        preview_url: format!("/api/datasets/{name}/train/0.png"),
    })
}

#[utoipa::path(get, path = "/api/datasets", tag = "datasets", responses((status = 200, body = [DatasetInfo]), (status = 401, body = ErrorBody)))]
pub async fn list_datasets(State(s): State<AppState>) -> ApiResult<Response> {
    s.blocking(|s| {
        let mut out: Vec<DatasetInfo> = DatasetName::ALL
            .iter()
            .filter_map(|d| info(s, d.as_str(), DatasetOrigin::BuiltIn, d.description().into(), None))
            .collect();
        for (name, summary, _) in s.store.datasets()? {
            let counts = serde_json::from_value::<Vec<usize>>(summary["train_counts"].clone()).ok();
            out.extend(info(s, &name, DatasetOrigin::Uploaded, "uploaded ImageFolder".into(), counts));
        }
        json_bytes(&out)
    })
    .await
}

/// The dataset's name in `POST /api/datasets?name=…`.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct UploadQuery {
    /// Lowercase letters, digits and dashes; not a built-in dataset's name.
    #[param(pattern = "^[a-z0-9][a-z0-9-]{0,47}$")]
    pub name: String,
    /// `true`: the zip's images join the uploaded dataset `name` (same classes, same
    /// layout), so a set larger than one upload may hold arrives in parts.
    #[serde(default)]
    pub append: bool,
}

/// A dataset upload's body: `Content-Type: application/zip` (or `application/octet-stream`,
/// what a plain binary upload sends), not empty.
pub struct ZipBody(pub Bytes);

impl FromRequest<AppState> for ZipBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, ApiError> {
        if !matches!(
            content_type(req.headers()).as_deref(),
            Some("application/zip" | "application/x-zip-compressed" | "application/octet-stream")
        ) {
            return Err(ApiError::UnsupportedMediaType(
                "send the dataset as 'Content-Type: application/zip' (or application/octet-stream)".into(),
            ));
        }
        let limit = state.limits.dataset_upload.max_zip_bytes;
        let bytes: Bytes = axum::body::to_bytes(req.into_body(), limit).await.map_err(|e| {
            let too_large = std::error::Error::source(&e).is_some_and(|s| s.is::<http_body_util::LengthLimitError>());
            if too_large {
                ApiError::TooLarge(format!(
                    "the zip is over this server's {} MiB limit (--dataset-zip-mb): upload it in parts with append=true",
                    limit >> 20
                ))
            } else {
                ApiError::BadRequest(format!("cannot read the body: {e}"))
            }
        })?;
        if bytes.is_empty() {
            return Err(ApiError::BadRequest("the body must be a zip of an ImageFolder tree".into()));
        }
        Ok(ZipBody(bytes))
    }
}

#[derive(Serialize, ToSchema)]
pub struct UploadedDataset {
    pub name: String,
    pub summary: DatasetSummary,
    pub preview_url: String,
}

impl From<UploadError> for ApiError {
    fn from(e: UploadError) -> Self {
        match e {
            UploadError::Io(io) => ApiError::Io(io),
            other => ApiError::field("dataset", other),
        }
    }
}

#[utoipa::path(post, path = "/api/datasets", tag = "datasets", params(UploadQuery),
    request_body(description = "a zip of `<class>/*.png|jpg` (or `train/<class>/…` and `test/<class>/…`), at least two classes, at most `--dataset-zip-mb` (64 MiB)",
        content((Vec<u8> = "application/zip"), (Vec<u8> = "application/octet-stream"))),
    responses(
        (status = 201, body = UploadedDataset),
        (status = 400, description = "no `name` in the query, or an empty body", body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 404, description = "append=true, and no uploaded dataset of that name", body = ErrorBody),
        (status = 409, description = "a dataset of that name exists (or, appending, a training reads it)", body = ErrorBody),
        (status = 413, body = ErrorBody),
        (status = 415, body = ErrorBody),
        (status = 422, description = "the zip failed a check; nothing was kept", body = ErrorBody),
        (status = 507, description = "over the disk quota; nothing was kept", body = ErrorBody)))]
pub async fn upload_dataset(State(s): State<AppState>, ApiQuery(q): ApiQuery<UploadQuery>, ZipBody(zip): ZipBody) -> ApiResult<Response> {
    let name = checked_name("name", &q.name)?.to_string();
    if DatasetName::ALL.iter().any(|d| d.as_str() == name) || name.parse::<crate::world::DatasetSpec>().is_ok() {
        return Err(ApiError::Conflict(format!("'{name}' is a built-in dataset")));
    }
    // One upload's images are decoded one at a time: it holds at most one of the largest.
    let side = s.limits.dataset_upload.max_image_side;
    let permit = s
        .upload_pixels
        .clone()
        .try_acquire_many_owned(side.saturating_mul(side))
        .map_err(|_| ApiError::Busy("other uploads are being decoded; retry shortly".into()))?;
    let uploaded = s
        .blocking(move |s| {
            let _permit = permit;
            if q.append {
                grow_dataset(s, &name, &zip)
            } else {
                store_dataset(s, &name, &zip)
            }
        })
        .await?;
    Ok((StatusCode::CREATED, axum::Json(uploaded)).into_response())
}

fn store_dataset(s: &AppState, name: &str, zip: &[u8]) -> ApiResult<UploadedDataset> {
    let dest = s.store.dataset_dir(name);
    if s.store.has_dataset(name) || dest.exists() {
        return Err(ApiError::Conflict(format!("a dataset '{name}' exists; delete it first")));
    }
    let summary = unpack_dataset(zip, &dest, &s.limits.dataset_upload)?;
    let used = s.disk_used.fetch_add(summary.bytes, std::sync::atomic::Ordering::SeqCst) + summary.bytes;
    let kept = if used > s.limits.disk_quota_bytes {
        Err(ApiError::InsufficientStorage(format!(
            "the dataset's {} bytes would put the server over its disk quota",
            summary.bytes
        )))
    } else {
        s.store
            .insert_dataset(name, &serde_json::to_value(&summary).map_err(anyhow::Error::from)?)
            .map_err(ApiError::from)
    };
    let kept = kept.and_then(|()| keep_part(s, name, 0, zip));
    if let Err(e) = kept {
        let _ = s.store.delete_dataset(name);
        let _ = std::fs::remove_dir_all(&dest);
        s.release_disk(summary.bytes);
        return Err(e);
    }
    Ok(UploadedDataset {
        preview_url: format!("/api/datasets/{name}/train/0.png"),
        name: name.to_string(),
        summary,
    })
}

/// With a shared store: the upload's zip as part `k` of the dataset's files, so every node
/// unpacks the same folder.
fn keep_part(s: &AppState, name: &str, k: usize, zip: &[u8]) -> ApiResult<()> {
    if s.store.is_shared() {
        crate::jobs::publish_dataset_part(s, name, k, zip)?;
    }
    Ok(())
}

/// Adds an upload's images to an uploaded dataset: checked whole as a first upload is,
/// then joined to the images it has.
fn grow_dataset(s: &AppState, name: &str, zip: &[u8]) -> ApiResult<UploadedDataset> {
    let Some((_, mut summary, _)) = s.store.datasets()?.into_iter().find(|d| d.0 == name) else {
        return Err(ApiError::NotFound(format!("no uploaded dataset '{name}' to add to")));
    };
    if s.store.training_reads(name)? {
        return Err(ApiError::Conflict(format!(
            "a training is reading '{name}': add to it once it ends"
        )));
    }
    // This node's folder as the store has it, before the new part joins it.
    s.sync_dataset(name).map_err(|e| ApiError::Internal(e.into()))?;
    let part = summary["parts"].as_u64().unwrap_or(1) as usize;
    let dest = s.store.dataset_dir(name);
    let added = crate::world::upload::unpack_part(zip, &dest, part, &s.limits.dataset_upload)?;
    let used = s.disk_used.fetch_add(added.bytes, std::sync::atomic::Ordering::SeqCst) + added.bytes;
    if used > s.limits.disk_quota_bytes {
        s.release_disk(added.bytes);
        return Err(ApiError::InsufficientStorage(format!(
            "the part's {} bytes would put the server over its disk quota",
            added.bytes
        )));
    }
    let add = |old: &serde_json::Value, more: &[usize]| -> serde_json::Value {
        let old: Vec<usize> = serde_json::from_value(old.clone()).unwrap_or_default();
        let sum: Vec<usize> = (0..old.len().max(more.len()))
            .map(|k| old.get(k).copied().unwrap_or(0) + more.get(k).copied().unwrap_or(0))
            .collect();
        serde_json::json!(sum)
    };
    summary["train_counts"] = add(&summary["train_counts"], &added.train_counts);
    summary["test_counts"] = add(&summary["test_counts"], &added.test_counts);
    summary["bytes"] = serde_json::json!(summary["bytes"].as_u64().unwrap_or(0) + added.bytes);
    summary["parts"] = serde_json::json!(part + 1);
    keep_part(s, name, part, zip)?;
    s.store.update_dataset(name, &summary)?;
    s.forget_dataset(name);
    Ok(UploadedDataset {
        preview_url: format!("/api/datasets/{name}/train/0.png"),
        name: name.to_string(),
        summary: serde_json::from_value(summary).map_err(anyhow::Error::from)?,
    })
}

#[utoipa::path(delete, path = "/api/datasets/{name}", tag = "datasets",
    params(("name" = String, Path, pattern = "^[a-z0-9][a-z0-9-]{0,47}$")),
    responses(
        (status = 204, description = "deleted"),
        (status = 401, body = ErrorBody),
        (status = 404, body = ErrorBody),
        (status = 409, description = "built in, or an unfinished training reads it", body = ErrorBody)))]
pub async fn delete_dataset(State(s): State<AppState>, ApiPath(name): ApiPath<String>) -> ApiResult<StatusCode> {
    s.blocking(move |s| {
        if DatasetName::ALL.iter().any(|d| d.as_str() == name) {
            return Err(ApiError::Conflict(format!("'{name}' is built in")));
        }
        let name = checked_name("name", &name)
            .map_err(|_| ApiError::NotFound(format!("no dataset '{}'", name.chars().take(48).collect::<String>())))?;
        if !s.store.has_dataset(name) {
            return Err(ApiError::NotFound(format!("no dataset '{name}'")));
        }
        if s.store.training_reads(name)? {
            return Err(ApiError::Conflict(format!("a training is reading '{name}': cancel it first")));
        }
        s.forget_dataset(name);
        let summary = s.store.datasets()?.into_iter().find(|d| d.0 == name).map(|d| d.1);
        s.store.delete_dataset(name)?;
        let _ = std::fs::remove_dir_all(s.store.dataset_dir(name));
        s.release_disk(summary.and_then(|v| v["bytes"].as_u64()).unwrap_or(0));
        Ok(StatusCode::NO_CONTENT)
    })
    .await
}

#[utoipa::path(get, path = "/api/datasets/{name}/{split}/{file}", tag = "datasets",
    params(("name" = String, Path, pattern = "^[a-z0-9][a-z0-9-]{0,47}$"), ("split" = SplitName, Path), ("file" = String, Path, description = "INDEX.png", pattern = "^[0-9]{1,9}\\.png$")),
    responses(
        (status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = ErrorBody),
        (status = 404, description = "no such dataset, split or index", body = ErrorBody)))]
pub async fn dataset_image(
    State(s): State<AppState>,
    ApiPath((name, split, file)): ApiPath<(String, SplitName, String)>,
) -> ApiResult<Response> {
    let index: usize = file
        .strip_suffix(".png")
        .filter(|i| !i.is_empty() && i.len() <= 9 && i.bytes().all(|b| b.is_ascii_digit()))
        .and_then(|i| i.parse().ok())
        .ok_or_else(|| ApiError::NotFound("expected INDEX.png".into()))?;
    s.blocking(move |s| {
        let ds = s.dataset(&name, split.into()).map_err(|e| ApiError::NotFound(e.to_string()))?;
        let sample = ds.get(index).map_err(|e| ApiError::NotFound(e.to_string()))?;
        Ok(png(sample.image.to_png()))
    })
    .await
}
