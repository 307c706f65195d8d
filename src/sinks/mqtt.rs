//! The MQTT sink (rumqttc, MQTT 3.1.1).
//!
//! Topics, with `<p>` = `topic_prefix` and `<i>` = the instrument name:
//! - `<p>/<i>/result`: one JSON summary per grid, QoS 1, not retained,
//!   delivered from the persisted outbox and removed from it only on the
//!   broker's PUBACK. At least once: a lost PUBACK means a repeat, which
//!   consumers drop by `key`.
//! - `<p>/<i>/status`: `online`, retained, published on every connect;
//!   `offline` retained as the last will (broker-detected loss) and on an
//!   orderly stop.
//! - `<p>/<i>/progress`: JSON while a grid is acquired and whenever the
//!   daemon's state changes (QoS 0, at most one per `progress_interval_ms`),
//!   with the status line `freeformd status` and systemd show.
//!
//! rumqttc reconnects when polled again after an error but without any
//! delay; here every session starts from a fresh client, and the pause
//! between attempts grows exponentially with jitter (`backoff_min_ms` to
//! `backoff_max_ms`), back to the minimum after a successful connect.
//! Results are sent one at a time: a result rate of a few per minute does
//! not need a window, and one in flight keeps the outbox order.

use super::outbox::{Entry, Outbox};
use crate::config::MqttConfig;
use crate::runtime::{Progress, Shared, SinkState};
use crate::util::backoff::Backoff;
use rumqttc::{AsyncClient, Event, LastWill, MqttOptions, Outgoing, Packet, QoS, Transport};
use serde::Serialize;
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A session at least this long counts as a working connection.
const HEALTHY_SESSION: Duration = Duration::from_secs(10);

/// How long an orderly stop waits for queued results to be acknowledged.
const STOP_GRACE: Duration = Duration::from_secs(3);

/// The progress message's schema and version
/// (`schemas/progress.schema.json`).
pub(crate) const PROGRESS_SCHEMA: &str = "freeformd.progress/1";

/// A progress message: the grid's progress and the daemon's status line.
#[derive(Clone, Debug, PartialEq, Serialize)]
struct ProgressMessage {
    schema: &'static str,
    #[serde(flatten)]
    progress: Progress,
    status: String,
}

/// rumqttc's view of `[mqtt]` (here, so the config layer needs no MQTT
/// client).
trait MqttConfigExt {
    fn options(&self, client_id: &str, will: Option<LastWill>) -> Result<MqttOptions, String>;
    fn tls_config(&self) -> Result<rustls::ClientConfig, String>;
}

impl MqttConfigExt for MqttConfig {
    /// rumqttc options; errors read like sentences (unreadable files).
    fn options(&self, client_id: &str, will: Option<LastWill>) -> Result<MqttOptions, String> {
        let mut o = MqttOptions::new(client_id, &self.host, self.port());
        o.set_keep_alive(Duration::from_secs(self.keep_alive_s));
        o.set_clean_session(true);
        o.set_max_packet_size(1 << 20, 1 << 20);
        if let Some(w) = will {
            o.set_last_will(w);
        }
        if let Some(user) = &self.username {
            let pass = match (&self.password, &self.password_file) {
                (Some(p), _) => p.clone(),
                (None, Some(f)) => std::fs::read_to_string(f)
                    .map_err(|e| format!("cannot read the password file {}: {e}", f.display()))?
                    .trim_end_matches(['\n', '\r'])
                    .to_string(),
                (None, None) => String::new(),
            };
            o.set_credentials(user, pass);
        }
        if self.tls {
            let tls = self.tls_config()?;
            o.set_transport(Transport::tls_with_config(
                rumqttc::TlsConfiguration::Rustls(Arc::new(tls)),
            ));
        }
        Ok(o)
    }

    fn tls_config(&self) -> Result<rustls::ClientConfig, String> {
        use rustls::pki_types::pem::{self, PemObject};
        use rustls::pki_types::{CertificateDer, PrivateKeyDer};
        let ca = self
            .ca_file
            .clone()
            .unwrap_or_else(|| PathBuf::from("/etc/ssl/certs/ca-certificates.crt"));
        // A file that cannot be opened says so; one that opens but is not
        // PEM says that instead.
        let unreadable = |p: &PathBuf, e: pem::Error| match e {
            pem::Error::Io(e) => format!("cannot read {}: {e}", p.display()),
            e => format!("{} is not a PEM file: {e}", p.display()),
        };
        let mut roots = rustls::RootCertStore::empty();
        for cert in CertificateDer::pem_file_iter(&ca).map_err(|e| unreadable(&ca, e))? {
            let cert = cert.map_err(|e| unreadable(&ca, e))?;
            roots
                .add(cert)
                .map_err(|e| format!("a certificate in {} is unusable: {e}", ca.display()))?;
        }
        if roots.is_empty() {
            return Err(format!("{} holds no certificate", ca.display()));
        }
        // ring rather than aws-lc-rs: no cmake/C toolchain in the build. It
        // lacks the post-quantum key exchange (hence deprecated upstream);
        // classical ECDHE is what plant brokers offer today.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let builder = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
            .with_safe_default_protocol_versions()
            .map_err(|e| format!("TLS setup: {e}"))?
            .with_root_certificates(roots);
        match (&self.client_cert, &self.client_key) {
            (Some(c), Some(k)) => {
                let certs = CertificateDer::pem_file_iter(c)
                    .map_err(|e| unreadable(c, e))?
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| format!("{} is not a PEM certificate: {e}", c.display()))?;
                let key = PrivateKeyDer::from_pem_file(k).map_err(|e| match e {
                    pem::Error::NoItemsFound => format!("{} holds no private key", k.display()),
                    pem::Error::Io(e) => format!("cannot read {}: {e}", k.display()),
                    e => format!("{} is not a PEM key: {e}", k.display()),
                })?;
                builder
                    .with_client_auth_cert(certs, key)
                    .map_err(|e| format!("the client certificate is unusable: {e}"))
            }
            _ => Ok(builder.with_no_client_auth()),
        }
    }
}

/// How the sink runs.
pub struct MqttSink {
    pub cfg: MqttConfig,
    pub instrument: String,
    pub outbox: Outbox,
    /// Publish `status` (online / offline last will) and `progress`: the
    /// daemon does, a `replay` does not.
    pub(crate) announce: bool,
    pub(crate) client_id: String,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Label {
    Result,
    Status,
    Progress,
}

enum End {
    Shutdown,
    /// The session ended; `since` is when it got its CONNACK, if it did.
    Lost {
        since: Option<Instant>,
        reason: String,
    },
}

impl MqttSink {
    pub fn new(cfg: MqttConfig, instrument: &str, outbox: Outbox, announce: bool) -> MqttSink {
        let client_id = cfg
            .client_id
            .clone()
            .unwrap_or_else(|| format!("freeformd-{instrument}"));
        MqttSink {
            cfg,
            instrument: instrument.to_string(),
            outbox,
            announce,
            client_id,
        }
    }

    /// Delivers until `shared.sinks_stop`; never returns early.
    pub fn run(self, shared: Arc<Shared>) {
        let rt = match crate::util::rt::current_thread("the MQTT sink") {
            Ok(rt) => rt,
            Err(e) => {
                tracing::error!("{e}; results stay in the outbox");
                return;
            }
        };
        rt.block_on(self.run_async(shared));
    }

    fn set_state(&self, shared: &Shared, state: &str, detail: Option<&str>) {
        shared.set_sink_state(
            super::SinkKind::Mqtt.name(),
            SinkState {
                broker: self.cfg.broker(),
                state: state.to_string(),
                detail: detail.map(str::to_string),
                queued: self.outbox.len(),
            },
        );
    }

    async fn run_async(self, shared: Arc<Shared>) {
        let mut backoff = Backoff::new(
            Duration::from_millis(self.cfg.backoff_min_ms),
            Duration::from_millis(self.cfg.backoff_max_ms),
        );
        let mut failures = 0u32;
        loop {
            self.set_state(&shared, "connecting", None);
            match self.session(&shared).await {
                End::Shutdown => {
                    self.set_state(&shared, "stopped", None);
                    return;
                }
                End::Lost { since, reason } => {
                    // Only a session that lasted resets the backoff: a
                    // broker that accepts and drops at once (a duplicate
                    // client id, a full queue) is retried ever more slowly.
                    if since.is_some_and(|t| t.elapsed() >= HEALTHY_SESSION) {
                        backoff.reset();
                        failures = 0;
                    }
                    failures += 1;
                    let delay = backoff.next_delay();
                    // Loud once, then quiet: a broker down for a night must
                    // not fill the journal.
                    if failures <= 1 {
                        tracing::warn!(broker = %self.cfg.broker(), %reason, queued = self.outbox.len(), "MQTT: not connected; results stay queued");
                    } else {
                        tracing::debug!(%reason, retry_ms = delay.as_millis() as u64, "MQTT: still not connected");
                    }
                    self.set_state(&shared, "disconnected", Some(&reason));
                    let end = Instant::now() + delay;
                    while Instant::now() < end {
                        if shared.sinks_stop.load(Ordering::SeqCst) {
                            self.set_state(&shared, "stopped", None);
                            return;
                        }
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                }
            }
        }
    }

    async fn session(&self, shared: &Shared) -> End {
        let topics = Topics {
            status: self.cfg.topic(&self.instrument, "status"),
            result: self.cfg.topic(&self.instrument, "result"),
            progress: self.cfg.topic(&self.instrument, "progress"),
        };
        let (client, mut erx, driver) = match self.connect(&topics).await {
            Ok(c) => c,
            Err(reason) => {
                return End::Lost {
                    since: None,
                    reason,
                }
            }
        };
        tracing::info!(broker = %self.cfg.broker(), client_id = %self.client_id, queued = self.outbox.len(), "MQTT connected");
        self.set_state(shared, "connected", None);
        let mut session = Session {
            sink: self,
            shared,
            client,
            topics,
            since: Instant::now(),
            sent: VecDeque::new(),
            awaiting: HashMap::new(),
            inflight: None,
            last_progress: None,
            stopping: None,
        };
        let end = session.run(&mut erx).await;
        driver.abort();
        end
    }

    /// A fresh client, its event loop driven on a task, and its CONNACK.
    async fn connect(
        &self,
        topics: &Topics,
    ) -> Result<(AsyncClient, EventRx, tokio::task::JoinHandle<()>), String> {
        let will = self
            .announce
            .then(|| LastWill::new(&topics.status, "offline", QoS::AtLeastOnce, true));
        let opts = self.cfg.options(&self.client_id, will)?;
        let (client, mut eventloop) = AsyncClient::new(opts, 64);
        let (etx, mut erx) = tokio::sync::mpsc::unbounded_channel();
        let driver = tokio::spawn(async move {
            loop {
                let ev = eventloop.poll().await;
                let stop = ev.is_err();
                if etx.send(ev).is_err() || stop {
                    break;
                }
            }
        });
        // CONNACK, within the connect timeout rumqttc applies (5 s) plus a margin.
        let connack = tokio::time::timeout(Duration::from_secs(10), async {
            loop {
                match erx.recv().await {
                    Some(Ok(Event::Incoming(Packet::ConnAck(_)))) => return Ok(()),
                    Some(Ok(_)) => continue,
                    Some(Err(e)) => return Err(format!("{e}")),
                    None => return Err("connection closed".into()),
                }
            }
        })
        .await
        .unwrap_or_else(|_| Err("no CONNACK within 10 s".into()));
        match connack {
            Ok(()) => Ok((client, erx, driver)),
            Err(reason) => {
                driver.abort();
                Err(reason)
            }
        }
    }

    /// `offline` (retained) on an orderly stop: the broker does not send the
    /// last will after a clean DISCONNECT.
    async fn goodbye(&self, client: &AsyncClient, erx: &mut EventRx, status_topic: &str) {
        if !self.announce {
            let _ = client.disconnect().await;
            return;
        }
        if client
            .publish(status_topic, QoS::AtLeastOnce, true, "offline")
            .await
            .is_err()
        {
            return;
        }
        let _ = tokio::time::timeout(Duration::from_secs(1), async {
            let mut pk = None;
            while let Some(Ok(ev)) = erx.recv().await {
                match ev {
                    // Earlier labels may still be outstanding; the status is
                    // the last publish, so its pkid is the last one out.
                    Event::Outgoing(Outgoing::Publish(p)) => pk = Some(p),
                    Event::Incoming(Packet::PubAck(a)) if Some(a.pkid) == pk => break,
                    _ => {}
                }
            }
        })
        .await;
        let _ = client.disconnect().await;
        let _ = tokio::time::timeout(Duration::from_millis(500), async {
            while let Some(Ok(ev)) = erx.recv().await {
                if matches!(ev, Event::Outgoing(Outgoing::Disconnect)) {
                    break;
                }
            }
        })
        .await;
    }
}

type EventRx = tokio::sync::mpsc::UnboundedReceiver<Result<Event, rumqttc::ConnectionError>>;

struct Topics {
    status: String,
    result: String,
    progress: String,
}

/// What to do after an event or a tick.
enum Flow {
    Go,
    /// A result was acknowledged: look at the outbox again at once (a
    /// backlog goes out at the broker's pace, not one per tick).
    Again,
    End(End),
}

/// One connected session: results one at a time from the outbox, each
/// removed on its PUBACK; progress at most every `progress_interval_ms`.
struct Session<'a> {
    sink: &'a MqttSink,
    shared: &'a Shared,
    client: AsyncClient,
    topics: Topics,
    /// When the CONNACK came.
    since: Instant,
    /// Publishes handed to the client, oldest first, until their pkid.
    sent: VecDeque<Label>,
    awaiting: HashMap<u16, Label>,
    inflight: Option<(Entry, Instant)>,
    last_progress: Option<(ProgressMessage, Instant)>,
    stopping: Option<Instant>,
}

impl Session<'_> {
    async fn run(&mut self, erx: &mut EventRx) -> End {
        if self.sink.announce {
            let online = self
                .client
                .publish(&self.topics.status, QoS::AtLeastOnce, true, "online")
                .await;
            if let Err(e) = online {
                return self.lost(e.to_string());
            }
            self.sent.push_back(Label::Status);
        }
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        loop {
            let flow = tokio::select! {
                ev = erx.recv() => self.on_event(ev),
                _ = tick.tick() => self.on_tick(erx).await,
            };
            match flow {
                Flow::Go => {}
                Flow::Again => tick.reset_immediately(),
                Flow::End(end) => return end,
            }
        }
    }

    fn lost(&self, reason: String) -> End {
        End::Lost {
            since: Some(self.since),
            reason,
        }
    }

    fn on_event(&mut self, ev: Option<Result<Event, rumqttc::ConnectionError>>) -> Flow {
        match ev {
            Some(Ok(Event::Outgoing(Outgoing::Publish(pkid)))) => {
                if let Some(label) = self.sent.pop_front() {
                    if pkid != 0 {
                        self.awaiting.insert(pkid, label);
                    }
                }
                Flow::Go
            }
            Some(Ok(Event::Incoming(Packet::PubAck(ack)))) => {
                if self.awaiting.remove(&ack.pkid) == Some(Label::Result) {
                    if let Some((e, t0)) = self.inflight.take() {
                        self.delivered(&e, t0);
                        return Flow::Again;
                    }
                }
                Flow::Go
            }
            Some(Ok(Event::Incoming(Packet::Disconnect))) => {
                Flow::End(self.lost("the broker disconnected".into()))
            }
            Some(Ok(_)) => Flow::Go,
            Some(Err(e)) => Flow::End(self.lost(e.to_string())),
            None => Flow::End(self.lost("connection closed".into())),
        }
    }

    fn delivered(&self, e: &Entry, t0: Instant) {
        if let Err(err) = self.sink.outbox.remove(e) {
            tracing::error!(entry = %e.path.display(), error = %err, "MQTT: delivered but cannot remove the outbox entry; it will be sent again");
        }
        tracing::info!(grid = e.publication.grid_id, key = %e.publication.key, ms = t0.elapsed().as_millis() as u64, "MQTT: result delivered");
        self.sink.set_state(self.shared, "connected", None);
    }

    async fn on_tick(&mut self, erx: &mut EventRx) -> Flow {
        if self.shared.sinks_stop.load(Ordering::SeqCst) {
            // A few seconds to deliver what the last moments produced;
            // whatever is left goes at the next start.
            let grace = *self.stopping.get_or_insert_with(Instant::now);
            let busy = self.inflight.is_some() || !self.sink.outbox.is_empty();
            if !busy || grace.elapsed() > STOP_GRACE {
                self.sink
                    .goodbye(&self.client, erx, &self.topics.status)
                    .await;
                return Flow::End(End::Shutdown);
            }
        }
        if let Err(reason) = self.send_result().await {
            return Flow::End(self.lost(reason));
        }
        if self.sink.announce {
            self.send_progress();
        }
        Flow::Go
    }

    /// The oldest queued result, unless one is in flight (which must be
    /// acknowledged within `ack_timeout_ms`).
    async fn send_result(&mut self) -> Result<(), String> {
        if let Some((e, t0)) = &self.inflight {
            let limit = Duration::from_millis(self.sink.cfg.ack_timeout_ms);
            if t0.elapsed() > limit {
                return Err(format!(
                    "no PUBACK for grid {} within {} ms",
                    e.publication.grid_id,
                    limit.as_millis()
                ));
            }
            return Ok(());
        }
        let Some(e) = self.sink.outbox.oldest() else {
            return Ok(());
        };
        let payload = serde_json::to_vec(&e.publication.summary).unwrap_or_default();
        self.client
            .publish(&self.topics.result, QoS::AtLeastOnce, false, payload)
            .await
            .map_err(|err| err.to_string())?;
        self.sent.push_back(Label::Result);
        self.inflight = Some((e, Instant::now()));
        Ok(())
    }

    /// Progress with the daemon's own words, so a dashboard sees why a
    /// machine went quiet ("waiting for /dev/...").
    fn send_progress(&mut self) {
        let p = ProgressMessage {
            schema: PROGRESS_SCHEMA,
            progress: self.shared.progress(),
            status: self.shared.status(),
        };
        let every = Duration::from_millis(self.sink.cfg.progress_interval_ms);
        let due = self
            .last_progress
            .as_ref()
            .is_none_or(|(v, t)| *v != p && t.elapsed() >= every);
        if !due {
            return;
        }
        let body = serde_json::to_vec(&p).unwrap_or_default();
        let published =
            self.client
                .try_publish(&self.topics.progress, QoS::AtMostOnce, false, body);
        if published.is_ok() {
            self.sent.push_back(Label::Progress);
        }
        self.last_progress = Some((p, Instant::now()));
    }
}
