//! Layer 4: the operator's web page, the JSON API it reads and `/metrics`,
//! served by the daemon when `[http]` is configured.
//!
//! One thread with its own single-threaded tokio runtime (as the PLC
//! server): a slow browser can never hold up acquisition or processing,
//! which never wait on it. The page is static HTML, CSS and JS compiled
//! into the binary (no CDN: shop-floor networks are often offline); it
//! polls `/api/status` and draws its trend charts as inline SVG.
//!
//! Bounds (`limits`): a connection limit held below the descriptor limit,
//! a header timeout, an idle timeout and a body limit, all before any
//! token is checked, so that no one can starve the acquisition of
//! descriptors by opening connections.
//!
//! Access: on a loopback address anyone on the machine may read; on any
//! other address the configuration must name a token, and every request
//! but `/login` needs it, as `Authorization: Bearer <token>` or the cookie
//! `/login?token=<token>` sets. Files are served only by their names in
//! the result's file list, from a result directory found by listing, so no
//! request path reaches anything else.

pub mod api;
pub mod limits;
pub mod metrics;

use crate::config::{Config, HttpConfig};
use crate::history::History;
use crate::runtime::Shared;
use axum::extract::{Path as UrlPath, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const STYLE_CSS: &str = include_str!("page/style.css");

/// The cookie `/login` sets.
const COOKIE: &str = "freeformd_token";

/// The most results one request may ask for.
const MAX_LAST: usize = 10_000;

/// What every handler reads.
#[derive(Clone)]
struct App {
    shared: Arc<Shared>,
    history: Arc<Mutex<History>>,
    results_dir: PathBuf,
    token: Option<String>,
    trend_parts: usize,
}

/// Binds `cfg.listen` and serves on a thread of its own, under
/// [`limits::Limits`]; returns the bound address.
pub fn start(
    cfg: &HttpConfig,
    shared: Arc<Shared>,
    history_path: &std::path::Path,
    results_dir: PathBuf,
) -> Result<SocketAddr, String> {
    let token = cfg.read_token()?;
    let history = History::open(history_path)?;
    let addr: SocketAddr = cfg
        .listen
        .parse()
        .map_err(|_| format!("http.listen {:?} is not an address", cfg.listen))?;
    let listener = std::net::TcpListener::bind(addr)
        .and_then(|l| l.set_nonblocking(true).map(|_| l))
        .map_err(|e| format!("cannot listen on {addr}: {e}"))?;
    let bound = listener.local_addr().map_err(|e| e.to_string())?;
    let plc = shared
        .config()
        .plc
        .as_ref()
        .map_or(0, |p| p.max_connections + 1);
    let (limits, lowered) = limits::Limits::of(cfg, limits::soft_nofile(), plc);
    if let Some(why) = lowered {
        tracing::warn!("{why}");
    }
    let app = App {
        shared,
        history: Arc::new(Mutex::new(history)),
        results_dir,
        token,
        trend_parts: cfg.trend_parts,
    };
    let span = tracing::Span::current();
    std::thread::Builder::new()
        .name("http".into())
        .spawn(move || {
            let _in = span.enter();
            serve(listener, app, limits);
        })
        .map_err(|e| format!("cannot start the web server thread: {e}"))?;
    Ok(bound)
}

fn serve(listener: std::net::TcpListener, app: App, limits: limits::Limits) {
    let rt = match crate::util::rt::current_thread("the web server") {
        Ok(rt) => rt,
        Err(e) => {
            tracing::error!("{e}");
            return;
        }
    };
    let shared = app.shared.clone();
    rt.block_on(async move {
        match tokio::net::TcpListener::from_std(listener) {
            Ok(l) => {
                limits::accept_loop(l, router(app, limits.max_body_bytes), limits, shared).await
            }
            Err(e) => tracing::error!(error = %e, "the web server cannot listen"),
        }
    });
}

fn router(app: App, max_body_bytes: u64) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { page(INDEX_HTML, "text/html; charset=utf-8") }),
        )
        .route(
            "/app.js",
            get(|| async { page(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/style.css",
            get(|| async { page(STYLE_CSS, "text/css; charset=utf-8") }),
        )
        .route("/api/status", get(status))
        .route("/api/results", get(results))
        .route("/api/measure", axum::routing::post(measure))
        .route("/api/results/{key}", get(result))
        .route("/api/results/{key}/files/{name}", get(file))
        .route("/api/trends", get(trends))
        .route("/metrics", get(metrics_page))
        .layer(axum::middleware::from_fn_with_state(app.clone(), authorise))
        .route("/login", get(login))
        .layer(axum::middleware::from_fn(move |req, next| {
            limits::limit_body(max_body_bytes, req, next)
        }))
        .with_state(app)
}

fn page(body: &'static str, kind: &'static str) -> Response {
    ([(header::CONTENT_TYPE, kind)], body).into_response()
}

/// A sentence with a status code, as plain text.
fn refuse(code: StatusCode, why: impl Into<String>) -> Response {
    let mut text: String = why.into();
    text.push('\n');
    let plain = [(header::CONTENT_TYPE, "text/plain; charset=utf-8")];
    (code, plain, text).into_response()
}

/// Lets a request through when no token is configured, or when it carries
/// the token as a bearer header or as the login cookie.
async fn authorise(State(app): State<App>, req: Request, next: Next) -> Response {
    let Some(token) = &app.token else {
        return next.run(req).await;
    };
    if presented(req.headers()).is_some_and(|t| same(t.as_bytes(), token.as_bytes())) {
        return next.run(req).await;
    }
    let mut r = refuse(
        StatusCode::UNAUTHORIZED,
        "this page needs the access token: open /login?token=<token> once, or send Authorization: Bearer <token>",
    );
    r.headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

/// The token a request presents, bearer header first.
fn presented(h: &HeaderMap) -> Option<String> {
    let bearer = h
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(|t| t.trim().to_string());
    bearer.or_else(|| {
        h.get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().split_once('='))
            .find(|(k, _)| *k == COOKIE)
            .map(|(_, v)| v.to_string())
    })
}

/// Compares in time independent of where the first difference is.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[derive(Deserialize)]
struct LoginQuery {
    token: String,
}

async fn login(State(app): State<App>, Query(q): Query<LoginQuery>) -> Response {
    let ok = app
        .token
        .as_ref()
        .is_none_or(|t| same(q.token.as_bytes(), t.as_bytes()));
    if !ok {
        return refuse(StatusCode::UNAUTHORIZED, "that is not the access token");
    }
    let cookie = format!("{COOKIE}={}; Path=/; HttpOnly; SameSite=Strict", q.token);
    let mut r = (StatusCode::SEE_OTHER, [(header::LOCATION, "/")]).into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}

async fn status(State(app): State<App>) -> Response {
    Json(api::StatusView::of(&app.shared, app.trend_parts)).into_response()
}

#[derive(Deserialize)]
struct LastQuery {
    last: Option<usize>,
}

#[derive(Deserialize)]
struct ResultsQuery {
    last: Option<usize>,
    part: Option<String>,
}

/// The body of `POST /api/measure`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MeasureBody {
    part: Option<String>,
}

/// `POST /api/measure` `{"part": "SERIAL"}` (or an empty body): 202 when
/// the daemon takes the trigger, 409 while it is busy or when it is not
/// triggered this way, 400 for a body or serial it cannot take.
async fn measure(State(app): State<App>, body: axum::body::Bytes) -> Response {
    use crate::protocol::part::{PartId, PartSource, Serial};
    use crate::runtime::TriggerRefusal;
    let body: MeasureBody = if body.iter().all(u8::is_ascii_whitespace) {
        MeasureBody { part: None }
    } else {
        match serde_json::from_slice(&body) {
            Ok(b) => b,
            Err(e) => {
                return refuse(
                    StatusCode::BAD_REQUEST,
                    format!("the body is not {{\"part\": \"SERIAL\"}}: {e}"),
                )
            }
        }
    };
    let serial = match body
        .part
        .as_deref()
        .map(|s| Serial::parse(s, "POST /api/measure"))
    {
        None => None,
        Some(Ok(s)) => Some(s),
        Some(Err(e)) => return refuse(StatusCode::BAD_REQUEST, e),
    };
    let part = PartId::new(serial, PartSource::Http);
    let shown = part.serial_str().unwrap_or("no serial").to_string();
    match app.shared.triggers.offer(part) {
        Ok(()) => (
            StatusCode::ACCEPTED,
            Json(serde_json::json!({"accepted": true, "part": shown})),
        )
            .into_response(),
        Err(TriggerRefusal::Busy(m) | TriggerRefusal::NotAccepted(m)) => {
            tracing::warn!(reason = %m, "trigger refused (POST /api/measure)");
            refuse(StatusCode::CONFLICT, m)
        }
    }
}

/// Runs `f` on the history off the runtime's thread. The handlers only
/// read, so a lock poisoned by a panic in one of them leaves a connection
/// with nothing half-written: the next request uses it again rather than
/// every page answering 500 until the daemon restarts.
async fn with_history<T: Send + 'static>(
    app: &App,
    f: impl FnOnce(&History, &Config) -> Result<T, String> + Send + 'static,
) -> Result<T, Response> {
    let history = app.history.clone();
    let cfg = app.shared.config();
    let joined = tokio::task::spawn_blocking(move || {
        let h = history
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        f(&h, &cfg)
    })
    .await;
    match joined {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(refuse(StatusCode::INTERNAL_SERVER_ERROR, e)),
        Err(e) => Err(refuse(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())),
    }
}

async fn results(State(app): State<App>, Query(q): Query<ResultsQuery>) -> Response {
    let last = q.last.unwrap_or(50).min(MAX_LAST);
    let part = q.part;
    let results_dir = app.results_dir.clone();
    match with_history(&app, move |h, cfg| {
        api::ResultsView::of(h, last, part.as_deref(), &results_dir, cfg)
    })
    .await
    {
        Ok(v) => Json(v).into_response(),
        Err(r) => r,
    }
}

async fn trends(State(app): State<App>, Query(q): Query<LastQuery>) -> Response {
    let last = q.last.unwrap_or(app.trend_parts).min(MAX_LAST);
    match with_history(&app, move |h, cfg| api::TrendsView::of(h, cfg, last)).await {
        Ok(v) => Json(v).into_response(),
        Err(r) => r,
    }
}

async fn result(State(app): State<App>, UrlPath(key): UrlPath<String>) -> Response {
    let Some(dir) = api::result_dir(&app.results_dir, &key) else {
        return missing(&app, key).await;
    };
    match api::summary_of(&dir, &key, &app.shared.config()) {
        Ok(s) => Json(s).into_response(),
        Err(e) => refuse(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

async fn file(State(app): State<App>, UrlPath((key, name)): UrlPath<(String, String)>) -> Response {
    let Some(dir) = api::result_dir(&app.results_dir, &key) else {
        return missing(&app, key).await;
    };
    let files = api::files_of(&dir, &app.shared.config());
    if !api::is_listed(&files, &name) {
        return refuse(
            StatusCode::NOT_FOUND,
            format!("result {key} has no file {name:?}"),
        );
    }
    let file = name.clone();
    match tokio::task::spawn_blocking(move || api::read_result_file(&dir, &file)).await {
        Ok(Ok(bytes)) => ([(header::CONTENT_TYPE, content_type(&name))], bytes).into_response(),
        Ok(Err(e)) => refuse(StatusCode::NOT_FOUND, format!("{name}: {e}")),
        Err(e) => refuse(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

/// The answer for a key with no result directory: 410 Gone with the
/// reason for one retention deleted (the page shows it instead of a dead
/// link), 404 for any other.
async fn missing(app: &App, key: String) -> Response {
    let lookup = {
        let key = key.clone();
        with_history(app, move |h, _| api::Missing::of(h, &key)).await
    };
    match lookup {
        Ok(m @ api::Missing::Retired) => refuse(StatusCode::GONE, m.why(&key)),
        Ok(m @ api::Missing::Unknown) => refuse(StatusCode::NOT_FOUND, m.why(&key)),
        Err(r) => r,
    }
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit_once('.').map(|(_, x)| x) {
        Some("json") => "application/json",
        Some("csv") => "text/csv; charset=utf-8",
        Some("png") => "image/png",
        Some("svg") => "image/svg+xml",
        Some("qif") => "application/xml",
        _ => "application/octet-stream",
    }
}

async fn metrics_page(State(app): State<App>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        metrics::render(&app.shared),
    )
        .into_response()
}
