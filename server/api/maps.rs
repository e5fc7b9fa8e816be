//! `/api/maps`: upload a map (PNG or JPEG), checked before it is decoded — its size from
//! the header against the side limit and the shared pixel budget of uploads in progress —
//! and stored as PNG within the disk quota; then read it back.

use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::common::{checked_id, new_id, png};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::extract::{ApiPath, ImageBody};
use super::state::AppState;
use crate::world::MapImage;

/// Largest accepted uploaded map, in pixels per side.
pub const MAX_MAP_SIDE: u32 = 4096;
/// How long an upload waits for its share of the pixel budget before a 429.
const PIXEL_WAIT: Duration = Duration::from_secs(10);

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(upload_map)).routes(routes!(get_map))
}

#[derive(Serialize, ToSchema)]
pub struct MapUploaded {
    pub id: String,
    pub width: usize,
    pub height: usize,
    pub url: String,
}

/// The image's side lengths from its header, without decoding it.
fn checked_dimensions(bytes: &[u8]) -> ApiResult<(u32, u32)> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::InvalidImage(format!("cannot read the image: {e}")))?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => {}
        _ => return Err(ApiError::InvalidImage("the image must be a PNG or a JPEG".into())),
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| ApiError::InvalidImage(format!("corrupt image: {e}")))?;
    if w == 0 || h == 0 || w > MAX_MAP_SIDE || h > MAX_MAP_SIDE {
        return Err(ApiError::TooLarge(format!(
            "{w}×{h} pixels: a map may be at most {MAX_MAP_SIDE} a side"
        )));
    }
    Ok((w, h))
}

#[utoipa::path(post, path = "/api/maps", tag = "maps",
    request_body(description = "a PNG or JPEG image, at most 8 MiB and 4096 px a side", content(
        (Vec<u8> = "image/png"),
        (Vec<u8> = "image/jpeg"))),
    responses(
        (status = 201, body = MapUploaded),
        (status = 400, description = "empty body", body = ErrorBody),
        (status = 401, body = ErrorBody),
        (status = 413, description = "over 8 MiB or over 4096 px a side", body = ErrorBody),
        (status = 415, description = "not image/png or image/jpeg", body = ErrorBody),
        (status = 422, description = "not a decodable PNG or JPEG", body = ErrorBody),
        (status = 429, description = "the upload pixel budget is in use", body = ErrorBody),
        (status = 507, description = "the disk quota is full", body = ErrorBody)))]
pub async fn upload_map(State(s): State<AppState>, ImageBody(bytes): ImageBody) -> ApiResult<(StatusCode, axum::Json<MapUploaded>)> {
    let (w, h) = checked_dimensions(&bytes)?;
    let pixels = w * h; // at most 4096² < 2^32
    let budget = s.upload_pixels.clone();
    let _permit = tokio::time::timeout(PIXEL_WAIT, budget.acquire_many_owned(pixels.min(s.limits.upload_pixel_budget)))
        .await
        .map_err(|_| ApiError::Busy("other uploads are being decoded; retry shortly".into()))?
        .map_err(|_| ApiError::Stopping)?;
    let uploaded = s
        .blocking(move |s| {
            let decoded = MapImage::decode(&bytes, 3).map_err(|e| ApiError::InvalidImage(format!("corrupt image: {e}")))?;
            let png_bytes = decoded.to_png();
            let len = png_bytes.len() as u64;
            if s.disk_used.load(Ordering::SeqCst) + len > s.limits.disk_quota_bytes {
                return Err(ApiError::InsufficientStorage(format!(
                    "the disk quota ({} MiB) is full; uploaded maps are not evicted",
                    s.limits.disk_quota_bytes >> 20
                )));
            }
            let id = new_id("map");
            s.disk_used.fetch_add(len, Ordering::SeqCst);
            s.store.insert_map(&id, decoded.width, decoded.height, &png_bytes)?;
            Ok(MapUploaded {
                url: format!("/api/maps/{id}.png"),
                id,
                width: decoded.width,
                height: decoded.height,
            })
        })
        .await?;
    Ok((StatusCode::CREATED, axum::Json(uploaded)))
}

#[utoipa::path(get, path = "/api/maps/{file}", tag = "maps", params(("file" = String, Path, description = "ID.png", pattern = "^[a-z0-9-]{1,64}\\.png$")),
    responses((status = 200, content_type = "image/png", body = Vec<u8>), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_map(State(s): State<AppState>, ApiPath(file): ApiPath<String>) -> ApiResult<Response> {
    let id = checked_id(file.strip_suffix(".png").unwrap_or(&file))?.to_string();
    let bytes = s
        .blocking(move |s| s.store.map_png(&id).map_err(|_| ApiError::NotFound(format!("no map '{id}'"))))
        .await?;
    Ok(png(bytes))
}
