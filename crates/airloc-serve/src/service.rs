//! The HTTP routes (axum on tokio): queries, room updates, the buildings, health and metrics.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use airloc_data::reloc::ImageObjects;
use airloc_infer::extract::Extractor;
use airloc_infer::{Encoders, Ensemble, InferError, Method, Query};
use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use tower_http::LatencyUnit;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnResponse, TraceLayer};

use crate::api::{ImageJson, LocateRequest, LocateResponse, Problem, Timing};
use crate::batch::{BatchOptions, Batcher};
use crate::metrics::Metrics;
use crate::store::{Store, StoreError, unknown_building};

/// How the service runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// The bearer token writes need (`--token-file`); without one, writes are refused.
    pub token: Option<String>,
    /// Reads need the token too.
    pub protect_reads: bool,
    /// Largest request body accepted, bytes.
    pub max_body_bytes: usize,
    /// A client that has not sent its whole request within this is answered 408.
    pub read_timeout: Duration,
    /// A request the service has not answered within this, once read, is answered 503.
    pub answer_timeout: Duration,
    /// How queries are gathered into batches.
    pub batch: BatchOptions,
    /// Rooms answered when a query does not say.
    pub top: usize,
    /// The calibration answers are judged by, in place of the one the database files hold.
    pub calibration: Option<airloc_infer::Calibration>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            token: None,
            protect_reads: false,
            max_body_bytes: 16 << 20,
            read_timeout: Duration::from_secs(10),
            answer_timeout: Duration::from_secs(10),
            batch: BatchOptions::default(),
            top: 5,
            calibration: None,
        }
    }
}

/// Everything a request needs.
pub struct Service {
    /// The databases, and their files.
    pub store: Arc<Store>,
    /// SuperPoint, for photos (none: photos are refused).
    pub extractor: Option<Arc<Extractor>>,
    /// The counters behind `/metrics`.
    pub metrics: Arc<Metrics>,
    pub(crate) batcher: Batcher,
    pub(crate) options: ServeOptions,
}

impl Service {
    /// Load the databases and start the batch workers.
    pub fn new(
        dbs: Vec<std::path::PathBuf>,
        enc: Encoders,
        extractor: Option<Extractor>,
        options: ServeOptions,
    ) -> Result<Arc<Service>, StoreError> {
        let enc = Arc::new(enc);
        let store = Arc::new(Store::open(dbs, enc.clone())?);
        if let Some(c) = &options.calibration {
            store.judge_by(c.clone())?;
        }
        let metrics = Arc::new(Metrics::default());
        let batcher = Batcher::start(options.batch, store.clone(), enc.clone(), metrics.clone());
        Ok(Arc::new(Service {
            store,
            extractor: extractor.map(Arc::new),
            metrics,
            batcher,
            options,
        }))
    }
}

/// An error answer: a status and a message naming what was wrong.
#[derive(Debug)]
pub(crate) struct ApiError(pub StatusCode, pub String);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let problem = Problem {
            kind: "about:blank".into(),
            title: self.0.canonical_reason().unwrap_or("error").into(),
            status: self.0.as_u16(),
            detail: self.1,
        };
        let mut r = (self.0, Json(problem)).into_response();
        r.headers_mut().insert(
            header::CONTENT_TYPE,
            header::HeaderValue::from_static(PROBLEM_JSON),
        );
        if self.0 == StatusCode::SERVICE_UNAVAILABLE {
            r.headers_mut()
                .insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        if self.0 == StatusCode::UNAUTHORIZED {
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
        }
        r
    }
}

/// The media type of an error answer (RFC 9457).
pub const PROBLEM_JSON: &str = "application/problem+json";

/// The OpenAPI document of this API, served at `/v1/openapi.json`.
pub const OPENAPI: &str = include_str!("../openapi.json");

/// Every route, as the router and the OpenAPI document name it (a test holds them equal).
pub const ROUTES: [(&str, &str); 11] = [
    ("post", "/v1/locate"),
    ("get", "/v1/buildings"),
    ("post", "/v1/buildings/{building}/rooms/{room}/images"),
    ("delete", "/v1/buildings/{building}/rooms/{room}"),
    ("post", "/v1/reload"),
    ("get", "/v1/openapi.json"),
    ("get", "/health"),
    ("get", "/health/live"),
    ("get", "/health/ready"),
    ("get", "/metrics"),
    ("get", "/"),
];

fn unprocessable(m: impl ToString) -> ApiError {
    ApiError(StatusCode::UNPROCESSABLE_ENTITY, m.to_string())
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        let status = match &e {
            StoreError::NotFound(_) => StatusCode::NOT_FOUND,
            StoreError::Refused(_) => StatusCode::UNPROCESSABLE_ENTITY,
            StoreError::File(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError(status, e.to_string())
    }
}

type Shared = State<Arc<Service>>;

/// The routes, with the body limit, the deadlines, the metrics and the access log around them.
pub fn router(service: Arc<Service>) -> Router {
    let limit = service.options.max_body_bytes;
    Router::new()
        .route("/v1/locate", post(locate))
        .route("/v1/buildings", get(buildings))
        .route(
            "/v1/buildings/{building}/rooms/{room}/images",
            post(add_image),
        )
        .route("/v1/buildings/{building}/rooms/{room}", delete(delete_room))
        .route("/v1/reload", post(reload))
        .route("/v1/openapi.json", get(openapi))
        .route("/health", get(health))
        .route("/health/live", get(live))
        .route("/health/ready", get(ready))
        .route("/metrics", get(metrics))
        .route("/", get(index))
        .fallback(|| async {
            ApiError(
                StatusCode::NOT_FOUND,
                "no such route: see /v1/openapi.json for the routes".into(),
            )
        })
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(service.clone(), deadlines))
        .layer(RequestBodyLimitLayer::new(limit))
        .layer(middleware::from_fn_with_state(service.clone(), track))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(access_span)
                .on_request(())
                .on_response(
                    DefaultOnResponse::new()
                        .level(tracing::Level::INFO)
                        .latency_unit(LatencyUnit::Micros),
                )
                .on_failure(()),
        )
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(service)
}

/// The access log's span: one line per answer (`DefaultOnResponse`: status and latency) under
/// the request's id, the client's `x-request-id` when it sent one, else a new UUID, which the
/// answer carries back.
fn access_span(req: &Request) -> tracing::Span {
    let id = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("-");
    tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path())
}

/// The two deadlines: a client has `read_timeout` to send its request, else 408 (the client is
/// slow); the service then has `answer_timeout` to answer it, else 503 with `Retry-After` (the
/// service is busy).
async fn deadlines(State(s): Shared, req: Request, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    let read = tokio::time::timeout(
        s.options.read_timeout,
        axum::body::to_bytes(body, usize::MAX),
    );
    let body = match read.await {
        Ok(Ok(body)) => body,
        Ok(Err(e)) if over_the_limit(&e) => return too_large(&s),
        Ok(Err(e)) => {
            return ApiError(
                StatusCode::BAD_REQUEST,
                format!("the request body could not be read: {e}"),
            )
            .into_response();
        }
        Err(_) => {
            return ApiError(
                StatusCode::REQUEST_TIMEOUT,
                format!(
                    "the request was not sent whole within {} ms (--read-timeout-ms)",
                    s.options.read_timeout.as_millis()
                ),
            )
            .into_response();
        }
    };
    let req = Request::from_parts(parts, Body::from(body));
    match tokio::time::timeout(s.options.answer_timeout, next.run(req)).await {
        Ok(resp) => resp,
        Err(_) => ApiError(
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "the service did not answer within {} ms (--answer-timeout-ms): it is busy; retry",
                s.options.answer_timeout.as_millis()
            ),
        )
        .into_response(),
    }
}

/// Whether a body failed because it passed `--max-body-mib`.
fn over_the_limit(e: &axum::Error) -> bool {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cause {
        if c.is::<http_body_util::LengthLimitError>() {
            return true;
        }
        cause = c.source();
    }
    false
}

fn too_large(s: &Service) -> Response {
    ApiError(
        StatusCode::PAYLOAD_TOO_LARGE,
        format!(
            "the request body is over the limit of {} bytes (--max-body-mib)",
            s.options.max_body_bytes
        ),
    )
    .into_response()
}

/// Count every answer by route and status, with its latency.
async fn track(State(s): Shared, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().clone();
    let mut resp = next.run(req).await;
    // The limit layer and the router's 405 answer with bodies of their own: say what
    // happened, as a problem.
    let status = resp.status();
    let plain = resp.headers().get(header::CONTENT_TYPE).is_none_or(|v| {
        v.as_bytes() != b"application/json" && v.as_bytes() != PROBLEM_JSON.as_bytes()
    });
    if plain && status == StatusCode::METHOD_NOT_ALLOWED {
        let allow: Vec<String> = ROUTES
            .iter()
            .filter(|(_, r)| *r == route)
            .map(|(m, _)| m.to_ascii_uppercase())
            .collect();
        let allow = allow.join(", ");
        let mut r = ApiError(
            status,
            format!("{route} does not take {method}; it takes {allow}"),
        )
        .into_response();
        if let Ok(v) = header::HeaderValue::from_str(&allow) {
            r.headers_mut().insert(header::ALLOW, v);
        }
        resp = r;
    } else if plain && status == StatusCode::PAYLOAD_TOO_LARGE {
        resp = too_large(&s);
    }
    s.metrics
        .request(method.as_str(), &route, status.as_u16(), start.elapsed());
    resp
}

/// Writes need the token; reads too with `--protect-reads`.
fn authorize(s: &Service, headers: &HeaderMap, write: bool) -> Result<(), ApiError> {
    if !write && !s.options.protect_reads {
        return Ok(());
    }
    let Some(token) = &s.options.token else {
        return Err(ApiError(
            StatusCode::FORBIDDEN,
            "this service was started without --token-file: writes are disabled".into(),
        ));
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    match given {
        Some(g) if same(g.as_bytes(), token.as_bytes()) => Ok(()),
        Some(_) => Err(ApiError(
            StatusCode::UNAUTHORIZED,
            "wrong bearer token".into(),
        )),
        None => Err(ApiError(
            StatusCode::UNAUTHORIZED,
            "this request needs `Authorization: Bearer <token>` (the --token-file's token)".into(),
        )),
    }
}

/// Equality in time independent of where the bytes differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn is_multipart(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"))
}

/// A body the service reads: JSON (also when no type is given) or a multipart form; anything
/// else is 415.
fn check_media_type(headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else {
        return Ok(());
    };
    let v = v.to_str().unwrap_or("").to_ascii_lowercase();
    let essence = v.split(';').next().unwrap_or("").trim();
    if essence == "application/json" || essence == "multipart/form-data" {
        Ok(())
    } else {
        Err(ApiError(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            format!(
                "Content-Type `{essence}`: expected application/json (keypoints) or multipart/form-data (a photo and its mask)"
            ),
        ))
    }
}

async fn body_bytes(s: &Arc<Service>, req: Request) -> Result<Bytes, ApiError> {
    Bytes::from_request(req, s)
        .await
        .map_err(|r| ApiError(r.status(), r.body_text()))
}

fn parse<T: serde::de::DeserializeOwned>(body: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(body)
        .map_err(|e| ApiError(StatusCode::BAD_REQUEST, format!("malformed JSON: {e}")))
}

/// A multipart upload: photos with their masks (in order), and text fields.
struct Upload {
    photos: Vec<(String, Bytes)>,
    masks: Vec<(String, Bytes)>,
    fields: Vec<(String, String)>,
}

async fn upload(s: &Arc<Service>, req: Request) -> Result<Upload, ApiError> {
    let mut mp = Multipart::from_request(req, s)
        .await
        .map_err(|r| ApiError(r.status(), r.body_text()))?;
    let mut up = Upload {
        photos: Vec::new(),
        masks: Vec::new(),
        fields: Vec::new(),
    };
    loop {
        let field = mp
            .next_field()
            .await
            .map_err(|e| ApiError(e.status(), e.body_text()))?;
        let Some(field) = field else { break };
        let name = field.name().unwrap_or_default().to_string();
        let file = field.file_name().unwrap_or(&name).to_string();
        let bytes = field
            .bytes()
            .await
            .map_err(|e| ApiError(e.status(), e.body_text()))?;
        match name.as_str() {
            "photo" => up.photos.push((file, bytes)),
            "mask" => up.masks.push((file, bytes)),
            _ => up
                .fields
                .push((name, String::from_utf8_lossy(&bytes).into_owned())),
        }
    }
    if up.photos.len() != up.masks.len() || up.photos.is_empty() {
        return Err(unprocessable(format!(
            "a multipart upload sends each `photo` with its `mask`: found {} photos and {} masks",
            up.photos.len(),
            up.masks.len()
        )));
    }
    Ok(up)
}

/// SuperPoint on uploaded photos, off the async threads; the time it took.
async fn photo_objects(
    s: &Arc<Service>,
    up: &Upload,
) -> Result<(Vec<ImageObjects>, Duration), ApiError> {
    let x = s.extractor.clone().ok_or_else(|| {
        unprocessable("this service was started without --superpoint: send keypoints as JSON")
    })?;
    let pairs: Vec<_> = up
        .photos
        .iter()
        .cloned()
        .zip(up.masks.iter().cloned())
        .collect();
    let start = Instant::now();
    let objects = blocking(move || {
        pairs
            .iter()
            .map(|((pn, p), (mn, m))| x.objects_of_bytes(p, Path::new(pn), m, Path::new(mn)))
            .collect::<Result<Vec<_>, InferError>>()
    })
    .await?
    .map_err(unprocessable)?;
    Ok((objects, start.elapsed()))
}

/// `f` on tokio's blocking threads (encoding, SuperPoint, file writes), off the async ones.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))
}

/// `POST /v1/locate`: keypoints as JSON, or photos and masks as multipart.
async fn locate(State(s): Shared, headers: HeaderMap, req: Request) -> Result<Response, ApiError> {
    let arrived = Instant::now();
    authorize(&s, &headers, false)?;
    check_media_type(&headers)?;
    let (request, images, keypoints) = if is_multipart(&headers) {
        let up = upload(&s, req).await?;
        let field = |n: &str| {
            up.fields
                .iter()
                .find(|(k, _)| k == n)
                .map(|(_, v)| v.clone())
        };
        let num = |n: &str| -> Result<Option<f32>, ApiError> {
            field(n)
                .map(|v| {
                    v.trim()
                        .parse::<f32>()
                        .map_err(|e| unprocessable(format!("{n}: {e}")))
                })
                .transpose()
        };
        let request = LocateRequest {
            images: Vec::new(),
            building: field("building"),
            method: field("method"),
            top: field("top")
                .map(|v| {
                    v.trim()
                        .parse::<usize>()
                        .map_err(|e| unprocessable(format!("top: {e}")))
                })
                .transpose()?,
            t_diff: num("t_diff")?,
            w: num("w")?,
            explain: match field("explain").as_deref().map(str::trim) {
                None | Some("false" | "0") => false,
                Some("true" | "1") => true,
                Some(other) => {
                    return Err(unprocessable(format!(
                        "explain: expected true, false, 1 or 0, found {other:?}"
                    )));
                }
            },
        };
        let (images, took) = photo_objects(&s, &up).await?;
        (request, images, Some(took))
    } else {
        let body = body_bytes(&s, req).await?;
        let request: LocateRequest = parse(&body)?;
        let images = request
            .images
            .iter()
            .enumerate()
            .map(|(i, im)| im.to_objects(&format!("images[{i}]"), &format!("query/{i}")))
            .collect::<Result<Vec<_>, _>>()
            .map_err(unprocessable)?;
        (request, images, None)
    };
    let method = match &request.method {
        Some(m) => Method::parse(m).map_err(unprocessable)?,
        None => Method::Airloc,
    };
    let ensemble = Ensemble::with(request.t_diff, request.w).map_err(unprocessable)?;
    if let Some(b) = &request.building {
        let snap = s.store.current();
        if !snap.db.scenes.iter().any(|sc| &sc.scene == b) {
            return Err(ApiError(StatusCode::NOT_FOUND, unknown_building(&snap, b)));
        }
    }
    let top = request.top.unwrap_or(s.options.top);
    let rx = s
        .batcher
        .submit(Query {
            images,
            method,
            ensemble,
            scene: request.building.clone(),
            matches: request.explain,
        })
        .map_err(|_| {
            ApiError(
                StatusCode::SERVICE_UNAVAILABLE,
                format!(
                    "the query queue is full ({} waiting): try again shortly",
                    s.options.batch.queue
                ),
            )
        })?;
    let answer = rx.await.map_err(|_| {
        ApiError(
            StatusCode::INTERNAL_SERVER_ERROR,
            "the batch worker stopped".into(),
        )
    })?;
    let mut located = answer.located.map_err(unprocessable)?;
    located.ranked.truncate(top);
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    Ok(Json(LocateResponse {
        located,
        timing: Timing {
            queue_ms: ms(answer.queue),
            compute_ms: ms(answer.compute),
            keypoints_ms: keypoints.map(ms),
            total_ms: ms(arrived.elapsed()),
            batch: answer.batch,
        },
    })
    .into_response())
}

/// `POST /v1/buildings/{b}/rooms/{r}/images`: a database image (JSON keypoints or a photo
/// and its mask); the room is encoded again and its file rewritten before the answer.
async fn add_image(
    State(s): Shared,
    axum::extract::Path((building, room)): axum::extract::Path<(String, String)>,
    headers: HeaderMap,
    req: Request,
) -> Result<Response, ApiError> {
    authorize(&s, &headers, true)?;
    check_media_type(&headers)?;
    let image = if is_multipart(&headers) {
        let up = upload(&s, req).await?;
        if up.photos.len() != 1 {
            return Err(unprocessable("a database image is one photo with its mask"));
        }
        photo_objects(&s, &up).await?.0.remove(0)
    } else {
        let body = body_bytes(&s, req).await?;
        let image = one_image(parse(&body)?)?;
        image
            .to_objects("image", &format!("{room}/upload"))
            .map_err(unprocessable)?
    };
    let store = s.store.clone();
    let info = blocking(move || store.add_image(&building, &room, image)).await??;
    Ok(Json(info).into_response())
}

/// A database image's JSON: an image, or a query body of one image (`{"images": [image]}`).
fn one_image(mut v: serde_json::Value) -> Result<ImageJson, ApiError> {
    if let Some(images) = v.get_mut("images") {
        let mut images: Vec<ImageJson> = serde_json::from_value(images.take()).map_err(|e| {
            ApiError(
                StatusCode::BAD_REQUEST,
                format!("malformed JSON: images: {e}"),
            )
        })?;
        if images.len() != 1 {
            return Err(unprocessable(format!(
                "images: a database image is one image, found {}",
                images.len()
            )));
        }
        return Ok(images.remove(0));
    }
    serde_json::from_value(v)
        .map_err(|e| ApiError(StatusCode::BAD_REQUEST, format!("malformed JSON: {e}")))
}

/// `DELETE /v1/buildings/{b}/rooms/{r}`.
async fn delete_room(
    State(s): Shared,
    axum::extract::Path((building, room)): axum::extract::Path<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    authorize(&s, &headers, true)?;
    let store = s.store.clone();
    let key = blocking(move || store.delete_room(&building, &room)).await??;
    Ok(Json(serde_json::json!({ "deleted": key })).into_response())
}

/// `POST /v1/reload`: read the database files again (a bad file is refused, memory kept).
async fn reload(State(s): Shared, headers: HeaderMap) -> Result<Response, ApiError> {
    authorize(&s, &headers, true)?;
    let store = s.store.clone();
    let rooms = blocking(move || store.reload()).await?.map_err(|e| {
        unprocessable(format!(
            "reload refused, still serving the databases in memory: {e}"
        ))
    })?;
    Ok(Json(serde_json::json!({ "rooms": rooms })).into_response())
}

async fn buildings(State(s): Shared, headers: HeaderMap) -> Result<Response, ApiError> {
    authorize(&s, &headers, false)?;
    Ok(Json(s.store.buildings()).into_response())
}

/// Liveness: the process answers.
async fn live() -> Response {
    Json(serde_json::json!({ "status": "ok", "version": env!("CARGO_PKG_VERSION") }))
        .into_response()
}

/// Readiness: rooms are held and the query queue has room; 503 otherwise.
async fn ready(State(s): Shared) -> Response {
    let rooms = s.store.current().db.room_count();
    let (queue, bound) = (s.batcher.depth(), s.options.batch.queue.max(1));
    let (status, why) = if rooms == 0 {
        (StatusCode::SERVICE_UNAVAILABLE, "no rooms held")
    } else if queue >= bound {
        (StatusCode::SERVICE_UNAVAILABLE, "the query queue is full")
    } else {
        (StatusCode::OK, "ready")
    };
    let body = serde_json::json!({
        "status": if status == StatusCode::OK { "ok" } else { "unavailable" },
        "reason": why, "rooms": rooms, "queue": queue, "queue_bound": bound,
        "version": env!("CARGO_PKG_VERSION"),
    });
    (status, Json(body)).into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

/// `/`: where to look.
async fn index() -> Response {
    Json(serde_json::json!({
        "service": "airloc serve",
        "version": env!("CARGO_PKG_VERSION"),
        "openapi": "/v1/openapi.json",
    }))
    .into_response()
}

async fn health(State(s): Shared) -> Response {
    let snap = s.store.current();
    Json(serde_json::json!({
        "status": "ok",
        "version": env!("CARGO_PKG_VERSION"),
        "buildings": snap.db.scenes.len(),
        "rooms": snap.db.room_count(),
        "queue": s.batcher.depth(),
        "superpoint": s.extractor.is_some(),
        "weights": snap.db.fingerprints,
    }))
    .into_response()
}

async fn metrics(State(s): Shared, headers: HeaderMap) -> Result<Response, ApiError> {
    authorize(&s, &headers, false)?;
    let text = s
        .metrics
        .render(s.batcher.depth(), s.store.current().db.room_count());
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response())
}

/// Serve on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Arc<Service>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router(service))
        .with_graceful_shutdown(shutdown)
        .await
}

/// Serve on `listen` until Ctrl-C or SIGTERM, on a runtime of its own; `ready` is told the
/// address bound (port 0 picks one).
pub fn run(
    service: Arc<Service>,
    listen: SocketAddr,
    ready: impl FnOnce(SocketAddr),
) -> std::io::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(listen).await?;
        ready(listener.local_addr()?);
        serve(listener, service, stop_signal()).await
    })
}

/// Ctrl-C or SIGTERM.
async fn stop_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
