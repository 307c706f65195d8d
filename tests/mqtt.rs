//! The MQTT sink against a real broker on loopback (Debian's `mosquitto`,
//! installed by `.ci/run`), checked with an independent client
//! (`mosquitto_sub`): delivery of results, status and progress; the broker
//! going away while a result is made and coming back; a daemon stopped with
//! undelivered results delivering them after its restart; the last will.

use cmm_sim::serial::{SerialOptions, SerialSim};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::*;

fn find(names: &[&str]) -> PathBuf {
    for n in names {
        for dir in ["/usr/sbin", "/usr/bin", "/usr/local/sbin", "/usr/local/bin"] {
            let p = Path::new(dir).join(n);
            if p.exists() {
                return p;
            }
        }
    }
    panic!("{names:?} not found: install the Debian packages mosquitto and mosquitto-clients (.ci/run does)");
}

/// A mosquitto on 127.0.0.1:`port` whose persistence (sessions of offline
/// subscribers, their queued QoS 1 messages) survives a restart.
struct Broker {
    child: Option<Child>,
    port: u16,
    dir: PathBuf,
}

impl Broker {
    fn new(dir: &Path, port: u16) -> Broker {
        Broker::with(dir, port, "allow_anonymous true\n")
    }

    /// `settings` follow the `listener` line (TLS, authentication).
    fn with(dir: &Path, port: u16, settings: &str) -> Broker {
        let dir = dir.join("broker");
        std::fs::create_dir_all(&dir).unwrap();
        // Started as root, mosquitto switches to the user `mosquitto`, who
        // cannot read the test's files; stay who we are.
        let user = Command::new("id").arg("-un").output().unwrap();
        let user = String::from_utf8_lossy(&user.stdout).trim().to_string();
        std::fs::write(
            dir.join("mosquitto.conf"),
            format!(
                "user {user}\nlistener {port} 127.0.0.1\n{settings}persistence true\npersistence_location {}/\nlog_dest file {}/broker.log\n",
                dir.display(),
                dir.display()
            ),
        )
        .unwrap();
        Broker {
            child: None,
            port,
            dir,
        }
    }

    fn start(&mut self) {
        let child = Command::new(find(&["mosquitto"]))
            .arg("-c")
            .arg(self.dir.join("mosquitto.conf"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        self.child = Some(child);
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "mosquitto did not start"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGTERM: mosquitto writes its persistence file and exits.
    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = terminate(c.id());
            let _ = c.wait();
        }
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `mosquitto_sub` with a persistent session (`-c -i id`, QoS 1), printing
/// `topic payload` lines to a file.
struct Subscriber {
    child: Child,
    out: PathBuf,
}

impl Subscriber {
    fn start(port: u16, id: &str, topic: &str, out: &Path) -> Subscriber {
        Subscriber::with(port, id, topic, out, &[])
    }

    /// `extra`: TLS and credential options.
    fn with(port: u16, id: &str, topic: &str, out: &Path, extra: &[&str]) -> Subscriber {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(out)
            .unwrap();
        let child = Command::new(find(&["mosquitto_sub"]))
            .args(["-h", "127.0.0.1", "-p", &port.to_string()])
            .args(["-i", id, "-c", "-q", "1", "-v", "-t", topic])
            .args(extra)
            .stdout(file)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        Subscriber {
            child,
            out: out.to_path_buf(),
        }
    }

    /// Complete lines only: the subscriber may be halfway through one.
    fn lines(&self) -> Vec<(String, String)> {
        let text = std::fs::read_to_string(&self.out).unwrap_or_default();
        let complete = text.rfind('\n').map_or("", |k| &text[..k]);
        complete
            .lines()
            .filter_map(|l| {
                let (t, p) = l.split_once(' ')?;
                Some((t.to_string(), p.to_string()))
            })
            .collect()
    }

    /// Publishes a probe on `topic` until the subscriber prints it: after
    /// that the subscription is in place.
    fn wait_subscribed(&self, port: u16, topic: &str) {
        let t0 = Instant::now();
        loop {
            let _ = Command::new(find(&["mosquitto_pub"]))
                .args(["-h", "127.0.0.1", "-p", &port.to_string()])
                .args(["-q", "1", "-t", topic, "-m", "probe"])
                .status();
            std::thread::sleep(Duration::from_millis(100));
            if self.lines().iter().any(|(_, p)| p == "probe") {
                return;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "subscriber not up");
        }
    }

    fn results(&self) -> Vec<serde_json::Value> {
        self.lines()
            .into_iter()
            .filter(|(t, p)| t.ends_with("/result") && p != "probe")
            .map(|(_, p)| {
                let v = serde_json::from_str(&p).expect("result payload is JSON");
                assert_summary(&v);
                v
            })
            .collect()
    }

    fn wait_results(&self, n: usize, env: &Env, limit: Duration) -> Vec<serde_json::Value> {
        let t0 = Instant::now();
        loop {
            let r = self.results();
            if r.len() >= n {
                return r;
            }
            assert!(
                t0.elapsed() < limit,
                "{} of {n} results arrived\n{}",
                r.len(),
                env.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Subscriber {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The retained status as a fresh client sees it.
fn retained_status(port: u16) -> String {
    let o = Command::new(find(&["mosquitto_sub"]))
        .args(["-h", "127.0.0.1", "-p", &port.to_string()])
        .args(["-t", "freeformd/cmm-t/status", "-C", "1", "-W", "5"])
        .output()
        .unwrap();
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

fn outbox_len(env: &Env) -> usize {
    std::fs::read_dir(env.dir.join("state/cmm-t/outbox/mqtt"))
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
                .count()
        })
        .unwrap_or(0)
}

fn mqtt_table(port: u16) -> String {
    format!(
        "{FAST}\n[tolerance]\nfit_rms_max_mm = 1.0\n\n[qif]\n\n[mqtt]\nport = {port}\nbackoff_min_ms = 100\nbackoff_max_ms = 800\nprogress_interval_ms = 100\n"
    )
}

fn sim(scans: usize, idle: Duration) -> SerialSim {
    let opts = SerialOptions {
        acks: true,
        rate: 2000.0,
        idle,
        linger: true,
        ..SerialOptions::default()
    };
    let scans: Vec<_> = (0..scans).map(|k| small(15, 15, 40 + k as u64)).collect();
    SerialSim::start(scans, opts).unwrap()
}

/// A broker on a free port and a persistent subscriber (`id`) on `topic`,
/// its output in `sub.txt`, known to be subscribed.
fn broker_and_subscriber(env: &Env, id: &str, topic: &str) -> (u16, Broker, Subscriber) {
    let port = free_port();
    let mut broker = Broker::new(&env.dir, port);
    broker.start();
    let sub = Subscriber::start(port, id, topic, &env.dir.join("sub.txt"));
    sub.wait_subscribed(port, "freeformd/cmm-t/result");
    (port, broker, sub)
}

#[test]
fn results_status_and_progress_reach_the_broker() {
    let env = Env::new("mqtt-deliver");
    let (port, mut broker, sub) = broker_and_subscriber(&env, "t-all", "freeformd/cmm-t/#");
    let sim = sim(2, Duration::from_millis(300));
    let cfg = env.config(&serial_instrument(&sim, true), &mqtt_table(port));
    env.run(&cfg, 2, Duration::from_secs(60));
    let results = sub.wait_results(2, &env, Duration::from_secs(10));
    // No fault: exactly once, in grid order, equal to the files.
    let keys: Vec<&str> = results.iter().map(|r| r["key"].as_str().unwrap()).collect();
    assert_eq!(keys, ["1", "2"]);
    for (k, m) in results.iter().enumerate() {
        let file = env.result(k as u32 + 1);
        assert_eq!(m["schema"], "freeformd.result/2");
        assert_eq!(m["grid_id"], file["grid_id"]);
        assert_eq!(m["instrument"], "cmm-t");
        assert_eq!(m["verdict"]["status"], "PASS");
        assert_eq!(m["verdict"], file["verdict"]);
        assert_eq!(m["fit"]["rms"], file["fit"]["rms"]);
        assert_eq!(
            m["filters"][0]["roughness"],
            file["filters"][0]["roughness"]
        );
        assert_eq!(m["files"]["qif"], "result.qif");
        assert_eq!(m["input_sha256"], file["input"]["sha256"]);
    }
    let lines = sub.lines();
    let status: Vec<&str> = lines
        .iter()
        .filter(|(t, _)| t == "freeformd/cmm-t/status")
        .map(|(_, p)| p.as_str())
        .collect();
    assert_eq!(status.first(), Some(&"online"), "{lines:?}");
    assert_eq!(status.last(), Some(&"offline"), "{lines:?}");
    let acquiring = lines
        .iter()
        .filter(|(t, _)| t == "freeformd/cmm-t/progress")
        .map(|(_, p)| {
            let v: serde_json::Value = serde_json::from_str(p).expect("progress payload is JSON");
            assert_schema("progress", &v);
            v
        })
        .filter(|p| p["state"] == "acquiring")
        .inspect(|p| {
            let status = p["status"].as_str().unwrap_or("");
            assert!(status.starts_with("grid "), "status line {p}");
        })
        .count();
    assert!(acquiring >= 1, "no progress message: {lines:?}");
    // Retained: a client connecting now learns the daemon is offline.
    assert_eq!(retained_status(port), "offline");
    assert_eq!(outbox_len(&env), 0);

    // `replay` without a daemon delivers by itself: same key, marked.
    let replay = |dir: &Path| {
        Command::new(bin())
            .args([
                "replay",
                "--config",
                cfg.to_str().unwrap(),
                "--timeout-s",
                "3",
            ])
            .arg(dir)
            .output()
            .unwrap()
    };
    let o = replay(&env.grid_dir(1));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let results = sub.wait_results(3, &env, Duration::from_secs(10));
    assert_eq!(results[2]["key"], "1");
    assert_eq!(results[2]["replayed"], true);
    assert_eq!(results[2]["fit"], results[0]["fit"]);
    // It does not pose as the instrument: the status stays offline.
    assert_eq!(retained_status(port), "offline");
    // Broker down: it says so, exits 1 and leaves the result queued.
    broker.stop();
    let o = replay(&env.grid_dir(2));
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stay queued"), "{err}");
    assert_eq!(outbox_len(&env), 1);
    // A directory without a result is refused by name.
    let o = replay(&env.dir);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no result.json"));
    sim.stop().unwrap();
}

#[test]
fn a_result_made_while_the_broker_is_down_is_delivered_when_it_is_back() {
    let env = Env::new("mqtt-outage");
    let (port, mut broker, sub) = broker_and_subscriber(&env, "t-outage", "freeformd/cmm-t/result");
    let out = sub.out.clone();
    // Grid 2 starts 4 s after grid 1: time to take the broker down.
    let sim = sim(2, Duration::from_secs(4));
    let cfg = env.config(&serial_instrument(&sim, true), &mqtt_table(port));
    let mut d = env.spawn(&cfg, 99);
    let first = sub.wait_results(1, &env, Duration::from_secs(30));
    assert_eq!(first[0]["key"], "1");
    assert!(
        !env.grid_dir(2).join("result.json").exists(),
        "grid 2 finished before the broker could be stopped; the scenario needs a longer idle"
    );
    drop(sub);
    broker.stop();
    env.wait_until(
        Duration::from_secs(30),
        "grid 2 never had a result waiting in the outbox",
        || env.grid_dir(2).join("result.json").exists() && outbox_len(&env) == 1,
    );
    // Nobody to deliver to: it stays queued (and acquisition goes on).
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(outbox_len(&env), 1);
    broker.start();
    // The subscriber's session was persisted by the broker; reconnecting
    // with the same id collects what was published meanwhile.
    let sub = Subscriber::start(port, "t-outage", "freeformd/cmm-t/result", &out);
    let all = sub.wait_results(2, &env, Duration::from_secs(30));
    assert_eq!(all[1]["key"], "2");
    assert_eq!(all[1]["grid_id"], 2);
    env.wait_until(Duration::from_secs(10), "the outbox never emptied", || {
        outbox_len(&env) == 0
    });
    assert!(env.log().contains("MQTT: not connected"), "{}", env.log());
    // `replay` next to a running daemon leaves the delivery to it.
    env.replay_through_the_daemon(&cfg, 1);
    let all = sub.wait_results(3, &env, Duration::from_secs(10));
    assert_eq!(
        (all[2]["key"].as_str(), all[2]["replayed"].as_bool()),
        (Some("1"), Some(true))
    );
    env.stop(&mut d);
    sim.stop().unwrap();
    broker.stop();
}

#[test]
fn undelivered_results_go_out_after_a_restart_and_a_crash_leaves_the_last_will() {
    let env = Env::new("mqtt-restart");
    let (port, mut broker, sub) =
        broker_and_subscriber(&env, "t-restart", "freeformd/cmm-t/result");
    let out = sub.out.clone();
    drop(sub);
    broker.stop();

    // First run: the broker is down throughout; the result stays queued.
    let sim = sim(1, Duration::from_millis(300));
    let cfg = env.config(&serial_instrument(&sim, true), &mqtt_table(port));
    env.run(&cfg, 1, Duration::from_secs(60));
    assert!(env.grid_dir(1).join("result.json").exists());
    assert_eq!(outbox_len(&env), 1, "{}", env.log());
    let o = Command::new(bin())
        .args(["status", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("sink mqtt: 1 queued"), "{text}");

    // Second run, broker back: the queued result goes out.
    broker.start();
    let sub = Subscriber::start(port, "t-restart", "freeformd/cmm-t/result", &out);
    let mut d = env.spawn(&cfg, 99);
    let got = sub.wait_results(1, &env, Duration::from_secs(30));
    assert_eq!(got[0]["key"], "1");
    assert_eq!(got[0]["fit"]["rms"], env.result(1)["fit"]["rms"]);
    env.wait_until(
        Duration::from_secs(10),
        "the queued result was not delivered, or the status is not online",
        || outbox_len(&env) == 0 && retained_status(port) == "online",
    );
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(sub.results().len(), 1, "delivered more than once");

    // kill -9: no goodbye, the broker publishes the last will.
    let _ = d.kill();
    let _ = d.wait();
    let t0 = Instant::now();
    while retained_status(port) != "offline" {
        assert!(t0.elapsed() < Duration::from_secs(10), "no last will");
        std::thread::sleep(Duration::from_millis(100));
    }
    sim.stop().unwrap();
    broker.stop();
}

fn openssl(dir: &Path, args: &[&str]) {
    let o = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl (the Debian package openssl; .ci/run installs it)");
    assert!(
        o.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A CA and a server certificate for 127.0.0.1 signed by it.
fn certificates(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-subj",
            "/CN=freeformd test CA",
            "-keyout",
            "ca.key",
            "-out",
            "ca.crt",
        ],
    );
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            "/CN=127.0.0.1",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
        ],
    );
    std::fs::write(
        dir.join("san.ext"),
        "subjectAltName = IP:127.0.0.1, DNS:localhost\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "san.ext",
            "-out",
            "server.crt",
        ],
    );
}

#[test]
fn tls_with_username_and_password_file() {
    let env = Env::new("mqtt-tls");
    let port = free_port();
    let pki = env.dir.join("pki");
    certificates(&pki);
    let passwd = pki.join("passwd");
    let o = Command::new(find(&["mosquitto_passwd"]))
        .arg("-b")
        .arg("-c")
        .arg(&passwd)
        .args(["line-7", "s3cret"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut broker = Broker::with(
        &env.dir,
        port,
        &format!(
            "cafile {0}/ca.crt\ncertfile {0}/server.crt\nkeyfile {0}/server.key\nallow_anonymous false\npassword_file {1}\n",
            pki.display(),
            passwd.display()
        ),
    );
    broker.start();
    let ca = pki.join("ca.crt").display().to_string();
    let sub = Subscriber::with(
        port,
        "t-tls",
        "freeformd/cmm-t/result",
        &env.dir.join("sub.txt"),
        &["--cafile", &ca, "-u", "line-7", "-P", "s3cret"],
    );
    std::fs::write(pki.join("mqtt.pass"), "wrong\n").unwrap();
    let sim = sim(1, Duration::from_millis(300));
    let table = |password_file: &str| {
        format!(
            "{FAST}\n[mqtt]\nport = {port}\ntls = true\nca_file = \"{}\"\nusername = \"line-7\"\npassword_file = \"{password_file}\"\nbackoff_min_ms = 100\nbackoff_max_ms = 400\n",
            pki.join("ca.crt").display()
        )
    };
    // Wrong password: refused, said so, kept.
    let cfg = env.config(
        &serial_instrument(&sim, true),
        &table(&pki.join("mqtt.pass").display().to_string()),
    );
    env.run(&cfg, 1, Duration::from_secs(60));
    assert_eq!(outbox_len(&env), 1);
    let log = env.log();
    assert!(log.contains("MQTT: not connected"), "{log}");
    // Right password: delivered over TLS after the restart.
    std::fs::write(pki.join("mqtt.pass"), "s3cret\n").unwrap();
    let mut d = env.spawn(&cfg, 99);
    let got = sub.wait_results(1, &env, Duration::from_secs(30));
    assert_eq!(got[0]["key"], "1");
    env.wait_until(Duration::from_secs(10), "the outbox never emptied", || {
        outbox_len(&env) == 0
    });
    env.stop(&mut d);
    sim.stop().unwrap();
    broker.stop();
}

/// One MQTT 3.1.1 packet from `s`: (first byte, body).
fn read_packet(s: &mut std::net::TcpStream) -> Option<(u8, Vec<u8>)> {
    use std::io::Read;
    let mut b = [0u8; 1];
    s.read_exact(&mut b).ok()?;
    let (mut len, mut shift) = (0usize, 0);
    loop {
        let mut d = [0u8; 1];
        s.read_exact(&mut d).ok()?;
        len |= ((d[0] & 0x7f) as usize) << shift;
        if d[0] & 0x80 == 0 {
            break;
        }
        shift += 7;
    }
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).ok()?;
    Some((b[0], body))
}

/// What a hand-written broker saw: (connection number, topic, payload).
type Seen = std::sync::Arc<std::sync::Mutex<Vec<(usize, String, Vec<u8>)>>>;

/// A broker written from the MQTT 3.1.1 specification, independent of
/// rumqttc and mosquitto, that on its first connection acknowledges
/// everything except results (the PUBACK "gets lost"), and on later ones
/// acknowledges everything.
fn withholding_broker() -> (u16, Seen) {
    use std::io::Write;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let seen: Seen = Default::default();
    let log = seen.clone();
    std::thread::spawn(move || {
        for (conn, stream) in listener.incoming().enumerate() {
            let Ok(mut s) = stream else { return };
            let log = log.clone();
            std::thread::spawn(move || {
                while let Some((first, body)) = read_packet(&mut s) {
                    match first >> 4 {
                        1 => {
                            let _ = s.write_all(&[0x20, 0x02, 0x00, 0x00]); // CONNACK
                        }
                        3 => {
                            let qos = (first >> 1) & 3;
                            let tlen = u16::from_be_bytes([body[0], body[1]]) as usize;
                            let topic = String::from_utf8_lossy(&body[2..2 + tlen]).to_string();
                            let mut at = 2 + tlen;
                            let pkid = if qos > 0 {
                                at += 2;
                                Some([body[at - 2], body[at - 1]])
                            } else {
                                None
                            };
                            let withhold = conn == 0 && topic.ends_with("/result");
                            log.lock().unwrap().push((conn, topic, body[at..].to_vec()));
                            if let (Some(id), false) = (pkid, withhold) {
                                let _ = s.write_all(&[0x40, 0x02, id[0], id[1]]);
                                // PUBACK
                            }
                        }
                        12 => {
                            let _ = s.write_all(&[0xD0, 0x00]); // PINGRESP
                        }
                        14 => return, // DISCONNECT
                        _ => {}
                    }
                }
            });
        }
    });
    (port, seen)
}

#[test]
fn a_result_whose_puback_is_lost_stays_queued_and_is_sent_again() {
    let env = Env::new("mqtt-puback");
    let (port, seen) = withholding_broker();
    let sim = sim(1, Duration::from_millis(300));
    let table = format!(
        "{FAST}\n[mqtt]\nport = {port}\nack_timeout_ms = 1000\nbackoff_min_ms = 100\nbackoff_max_ms = 400\n"
    );
    let cfg = env.config(&serial_instrument(&sim, true), &table);
    let mut d = env.spawn(&cfg, 99);
    let results = |conn: usize| -> Vec<Vec<u8>> {
        seen.lock()
            .unwrap()
            .iter()
            .filter(|(c, t, _)| *c == conn && t == "freeformd/cmm-t/result")
            .map(|(_, _, p)| p.clone())
            .collect()
    };
    let t0 = Instant::now();
    while results(1).is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(30), "{}", env.log());
        // Unacknowledged, it must stay queued.
        if !results(0).is_empty() {
            assert_eq!(outbox_len(&env), 1, "removed without a PUBACK");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // The same message again, on the next connection, and then it is gone.
    assert_eq!(results(0).len(), 1);
    assert_eq!(results(0)[0], results(1)[0]);
    let m: serde_json::Value = serde_json::from_slice(&results(1)[0]).unwrap();
    assert_summary(&m);
    assert_eq!(m["key"], "1");
    env.wait_until(Duration::from_secs(10), "the outbox never emptied", || {
        outbox_len(&env) == 0
    });
    assert!(env.log().contains("no PUBACK"), "{}", env.log());
    env.stop(&mut d);
    // The clean stop said goodbye on the status topic.
    let status: Vec<Vec<u8>> = seen
        .lock()
        .unwrap()
        .iter()
        .filter(|(_, t, _)| t == "freeformd/cmm-t/status")
        .map(|(_, _, p)| p.clone())
        .collect();
    assert_eq!(status.last().map(|p| p.as_slice()), Some(&b"offline"[..]));
    sim.stop().unwrap();
}

#[test]
fn a_grid_that_cannot_be_evaluated_is_published_with_its_reason() {
    use cmm_sim::serial::SerialFaults;
    let env = Env::new("mqtt-failure");
    let (port, mut broker, sub) = broker_and_subscriber(&env, "t-fail", "freeformd/cmm-t/result");
    // No acks and a fifth of the points lost: coverage below min_coverage.
    let opts = SerialOptions {
        acks: false,
        linger: true,
        faults: SerialFaults {
            drop: 0.2,
            ..SerialFaults::default()
        },
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small(12, 10, 7)], opts).unwrap();
    let cfg = env.config(&serial_instrument(&sim, false), &mqtt_table(port));
    env.run(&cfg, 1, Duration::from_secs(60));
    let m = &sub.wait_results(1, &env, Duration::from_secs(10))[0];
    let file = env.failure(1);
    assert_eq!(m["key"], "1");
    assert_eq!(m["verdict"]["status"], "NOT_EVALUATED");
    assert_eq!(m["failure"], file["failure"]);
    assert!(
        m["failure"]
            .as_str()
            .unwrap()
            .contains("below min_coverage"),
        "{m}"
    );
    assert!(m.get("fit").is_none() && m.get("filters").is_none(), "{m}");
    assert_eq!(m["files"]["failure"], "failure.json");
    assert_eq!(outbox_len(&env), 0);
    sim.stop().unwrap();
    broker.stop();
}
