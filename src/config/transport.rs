//! The typed transport: every transport's keys resolved once, at load,
//! into the one value its source is given.
//!
//! A transport's keys are written in its own table (`[serial]`, `[tcp]`,
//! `[modbus]`, `[ipp]`, `[folder]`, `[xyz]` for point lists) or, as
//! before those tables, flat in `[instrument]`. Both are read here, once:
//! a flat key gives a located deprecation warning (or, if the transport
//! does not use it, a warning to remove it), a key given both ways is a
//! located error, and what comes out is a [`Transport`] whose variant holds
//! exactly the checked options of its transport. Nothing after this reads
//! a key again, so no source has to trust validation to have run (no
//! default stands in for a key that "cannot" be missing), and the match
//! on [`TransportKind`] in [`Config::resolve_transport`] makes the compiler
//! ask a new transport for its keys and checks.

use super::error::{find_key_line, find_table_line, Locator};
use super::{Config, DEFAULT_TIMEOUT_MS};
use super::{
    ConfigError, FolderConfig, InstrumentConfig, IppConfig, Parity, StopBits, TransportKind,
    WordOrderSetting,
};
use crate::protocol::cmml::ScanOrder;
use crate::protocol::xyz_format::PointFormat;
use std::path::PathBuf;
use std::time::Duration;

/// How freeformd reaches the instrument, with the checked options of that
/// transport and nothing else.
#[derive(Clone, Debug, PartialEq)]
pub enum Transport {
    /// A serial port carrying a line protocol.
    Serial {
        path: PathBuf,
        baud: u32,
        line: Line,
    },
    /// A line protocol over TCP, connecting to a serial device server.
    Tcp {
        address: String,
        /// Silence this long while a grid is open drops the connection.
        idle_timeout: Duration,
        line: Line,
    },
    /// A line protocol over TCP, accepting one device server at a time.
    TcpListen {
        listen: String,
        idle_timeout: Duration,
        line: Line,
    },
    ModbusTcp {
        address: String,
        modbus: ModbusOptions,
    },
    ModbusRtu {
        path: PathBuf,
        baud: u32,
        parity: Parity,
        stop_bits: StopBits,
        modbus: ModbusOptions,
    },
    /// The built-in instrument on a pty pair (CMML/1 with acks; `[simulated]`
    /// says what it measures).
    Simulated,
    /// An I++ DME server measuring the `[ipp]` plan.
    Ipp {
        address: String,
        /// Per command, for its `&` and for its `%`.
        timeout: Duration,
        ipp: IppConfig,
    },
    /// The watched export folder of `[folder]`.
    Folder(FolderConfig),
}

/// The line protocol on a serial port or a TCP link to one.
#[derive(Clone, Debug, PartialEq)]
pub enum Line {
    /// CMML/1; `acks`: `$ACK` after the journal is synced, `$NAK` on gaps.
    Cmml { acks: bool },
    /// Plain point lists (never acknowledged).
    Xyz(Xyz),
}

/// The `[xyz]` point lists: how a line reads and which lattice it fills.
#[derive(Clone, Debug, PartialEq)]
pub struct Xyz {
    pub format: PointFormat,
    /// Lines skipped at the start of every grid (a controller's header).
    pub(crate) skip_header: usize,
    /// `[nu, nv]`, at least 2 each: a grid ends after nu * nv points.
    pub lattice: [u32; 2],
    pub order: ScanOrder,
    /// A gap this long ends the grid early (incomplete).
    pub(crate) idle_gap: Duration,
}

/// What both Modbus transports poll with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModbusOptions {
    pub unit_id: u8,
    pub word_order: WordOrderSetting,
    pub poll: Duration,
    /// Every request runs under it.
    pub timeout: Duration,
}

impl Transport {
    /// The `transport = ...` this value was resolved from.
    pub fn kind(&self) -> TransportKind {
        match self {
            Transport::Serial { .. } => TransportKind::Serial,
            Transport::Tcp { .. } => TransportKind::Tcp,
            Transport::TcpListen { .. } => TransportKind::TcpListen,
            Transport::ModbusTcp { .. } => TransportKind::ModbusTcp,
            Transport::ModbusRtu { .. } => TransportKind::ModbusRtu,
            Transport::Simulated => TransportKind::Simulated,
            Transport::Ipp { .. } => TransportKind::Ipp,
            Transport::Folder(_) => TransportKind::Folder,
        }
    }

    /// Where the instrument is, for people: the device or the address.
    pub(crate) fn device_label(&self) -> String {
        match self {
            Transport::Serial { path, baud, .. } => format!("{} at {baud} baud", path.display()),
            Transport::Tcp { address, .. } => format!("connect to {address}"),
            Transport::TcpListen { listen, .. } => format!("listen on {listen}"),
            Transport::ModbusTcp { address, modbus } => {
                format!("{address}, unit {}", modbus.unit_id)
            }
            Transport::ModbusRtu {
                path, baud, modbus, ..
            } => format!("{} at {baud} baud, unit {}", path.display(), modbus.unit_id),
            Transport::Simulated => "built-in pseudo-terminal".into(),
            Transport::Ipp { address, .. } => format!("I++ DME server {address}"),
            Transport::Folder(f) => format!("the folder {}", f.path.display()),
        }
    }
}

/// A finding of the resolution: the `table.key` it names (`key` empty for
/// the table itself) and, where that key is not written, the key whose
/// line shows the choice that asks for it.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Finding {
    pub table: &'static str,
    pub key: &'static str,
    pub message: String,
    pub(crate) asked_by: Option<(&'static str, &'static str)>,
}

impl Finding {
    pub fn new(table: &'static str, key: &'static str, message: String) -> Finding {
        Finding {
            table,
            key,
            message,
            asked_by: None,
        }
    }

    /// The finding at its file, line and key.
    pub(crate) fn locate(&self, at: &Locator) -> ConfigError {
        let (table, key) = self.asked_by.unwrap_or((self.table, self.key));
        let line = match key {
            "" => find_table_line(at.text, table),
            k => find_key_line(at.text, table, k).or_else(|| find_table_line(at.text, table)),
        };
        ConfigError {
            file: at.origin.to_path_buf(),
            line,
            column: line.map(|_| 1),
            key: Some(match self.key {
                "" => self.table.to_string(),
                k => format!("{}.{k}", self.table),
            }),
            message: self.message.clone(),
        }
    }
}

/// One table a transport reads: its name, and whether the file has it.
#[derive(Clone, Copy, Debug)]
pub(super) struct Table {
    pub name: &'static str,
    pub written: bool,
}

/// The resolution's bookkeeping: which flat keys were read (and warned),
/// which tables were used, and where each key came from.
pub(super) struct Resolver<'a> {
    pub flat: &'a InstrumentConfig,
    kind: TransportKind,
    taken: Vec<&'static str>,
    /// Tables a flat key stood in for.
    flat_for: Vec<&'static str>,
    used: Vec<&'static str>,
    origins: Vec<(&'static str, &'static str)>,
    warnings: Vec<Finding>,
}

/// Where each transport key was read: its table, or `instrument` for a
/// deprecated flat key (so a later finding, such as check-config's missing
/// serial device, is named where the key was written).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Origins(Vec<(&'static str, &'static str)>);

impl Origins {
    /// The table `key` was read from (`"instrument"` for a flat key);
    /// `None` when it was left at its default.
    pub(crate) fn table_of(&self, key: &str) -> Option<&'static str> {
        self.0.iter().find(|(k, _)| *k == key).map(|(_, t)| *t)
    }
}

/// What the resolution gives: the value, where its keys came from, and
/// what the file earns a warning for.
pub(super) struct Resolved {
    pub transport: Transport,
    pub(crate) origins: Origins,
    /// Deprecated and unused keys and tables.
    pub warnings: Vec<Finding>,
}

impl<'a> Resolver<'a> {
    /// `name` is a table this transport reads.
    pub fn table(&mut self, name: &'static str, written: bool) -> Table {
        self.used.push(name);
        Table { name, written }
    }

    /// `key` of `table` as written there, or flat in `[instrument]`
    /// (warned as deprecated); both is an error.
    pub fn pick<T: Clone>(
        &mut self,
        table: Table,
        key: &'static str,
        written: &Option<T>,
        flat: &Option<T>,
    ) -> Result<Option<T>, Finding> {
        match (written, flat) {
            (Some(_), Some(_)) => Err(Finding::new(
                table.name,
                key,
                format!(
                    "is given twice, here and as instrument.{key}: remove instrument.{key} \
                     (the transport keys of [instrument] are deprecated)"
                ),
            )),
            (Some(v), None) => {
                self.origins.push((key, table.name));
                Ok(Some(v.clone()))
            }
            (None, Some(v)) => {
                self.taken.push(key);
                self.flat_for.push(table.name);
                self.origins.push((key, "instrument"));
                self.warnings.push(Finding::new(
                    "instrument",
                    key,
                    format!(
                        "is deprecated in [instrument]: write it in [{}] (transport keys in \
                         [instrument] are read in this release and refused in the next)",
                        table.name
                    ),
                ));
                Ok(Some(v.clone()))
            }
            (None, None) => Ok(None),
        }
    }

    /// A key the transport cannot do without. Missing, it is named where
    /// it belongs: in the old flat shape (`table` absent, flat keys
    /// standing in for it) as `instrument.key`, otherwise as `table.key`,
    /// shown at the table or at the key that asks for it.
    pub(crate) fn require<T>(
        &self,
        table: Table,
        key: &'static str,
        value: Option<T>,
        asked_by: (&'static str, &'static str),
        message: impl FnOnce() -> String,
    ) -> Result<T, Finding> {
        let Some(v) = value else {
            let old_shape = !table.written && self.flat_for.contains(&table.name);
            let mut f = Finding::new(table.name, key, message());
            if old_shape {
                f.table = "instrument";
            } else if !table.written {
                f.asked_by = Some(asked_by);
            }
            return Err(f);
        };
        Ok(v)
    }

    /// A key of a shared table this transport (or this protocol) does not
    /// take: an error there, so a table says only what is used.
    pub fn refuse(
        &self,
        table: Table,
        key: &'static str,
        written: bool,
        why: impl FnOnce() -> String,
    ) -> Result<(), Finding> {
        match written {
            true => Err(Finding::new(table.name, key, why())),
            false => Ok(()),
        }
    }

    /// The table `key` was read from (its own when left at the default).
    pub fn origin(&self, key: &'static str, table: Table) -> &'static str {
        self.origins
            .iter()
            .find(|(k, _)| *k == key)
            .map_or(table.name, |(_, t)| *t)
    }

    /// A problem with the value of `key`, named where it was written.
    pub fn at(&self, table: Table, key: &'static str, message: String) -> Finding {
        Finding::new(self.origin(key, table), key, message)
    }

    /// The transport `[instrument]` names.
    pub fn kind(&self) -> TransportKind {
        self.kind
    }
}

/// The key whose line shows that a transport's table is needed.
pub(super) const TRANSPORT_KEY: (&str, &str) = ("instrument", "transport");

/// `timeout_ms` and the like: positive (the default when not given).
pub(super) fn positive_ms(
    r: &Resolver,
    table: Table,
    key: &'static str,
    value: Option<u64>,
    default: u64,
) -> Result<Duration, Finding> {
    match value.unwrap_or(default) {
        0 => Err(r.at(table, key, "must be positive".into())),
        ms => Ok(Duration::from_millis(ms)),
    }
}

/// `baud`: positive (115200 when not given).
pub(super) fn positive_baud(
    r: &Resolver,
    table: Table,
    value: Option<u32>,
) -> Result<u32, Finding> {
    match value.unwrap_or(super::DEFAULT_BAUD) {
        0 => Err(r.at(table, "baud", "must be positive".into())),
        baud => Ok(baud),
    }
}

/// `key` of a TCP transport: `host:port` with a port number.
pub(super) fn host_port(
    r: &Resolver,
    table: Table,
    key: &'static str,
    value: String,
    example: &str,
) -> Result<String, Finding> {
    match value.rsplit_once(':') {
        Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => Ok(value),
        _ => Err(r.at(
            table,
            key,
            format!("{value:?} is not host:port (e.g. {example:?})"),
        )),
    }
}

impl Config {
    /// The one [`Transport`] the tables (and the deprecated flat keys)
    /// describe, with the warnings the file earns; the first problem
    /// otherwise. One arm per transport, no catch-all: a new transport is
    /// asked here for its keys and checks.
    pub(super) fn resolve_transport(&self) -> Result<Resolved, Finding> {
        let mut r = Resolver {
            flat: &self.instrument,
            kind: self.instrument.transport,
            taken: Vec::new(),
            flat_for: Vec::new(),
            used: Vec::new(),
            origins: Vec::new(),
            warnings: Vec::new(),
        };
        let transport = match self.instrument.transport {
            TransportKind::Serial => super::line::serial(&mut r, self)?,
            TransportKind::Tcp => super::line::tcp(&mut r, self, false)?,
            TransportKind::TcpListen => super::line::tcp(&mut r, self, true)?,
            TransportKind::ModbusTcp => super::modbus::tcp(&mut r, self)?,
            TransportKind::ModbusRtu => super::modbus::rtu(&mut r, self)?,
            TransportKind::Simulated => Transport::Simulated,
            TransportKind::Ipp => self.ipp_transport(&mut r)?,
            TransportKind::Folder => self.folder_transport()?,
        };
        r.warn_unused(self);
        Ok(Resolved {
            transport,
            origins: Origins(r.origins),
            warnings: r.warnings,
        })
    }

    /// `transport = "ipp"`: `[ipp]` with the plan and the server.
    fn ipp_transport(&self, r: &mut Resolver) -> Result<Transport, Finding> {
        let Some(ipp) = &self.ipp else {
            return Err(Finding::new(
                "instrument",
                "transport",
                "transport \"ipp\" needs an [ipp] table with the plan, e.g. plan = \"nominal.csv\""
                    .into(),
            ));
        };
        let t = r.table("ipp", true);
        let flat = r.flat;
        let address = r.pick(t, "address", &ipp.address, &flat.address)?;
        let timeout = r.pick(t, "timeout_ms", &ipp.timeout_ms, &flat.timeout_ms)?;
        let address = r.require(t, "address", address, TRANSPORT_KEY, || {
            "transport \"ipp\" needs the I++ server, e.g. address = \"192.168.0.30:1294\"".into()
        })?;
        let timeout = positive_ms(r, t, "timeout_ms", timeout, DEFAULT_TIMEOUT_MS)?;
        Ok(Transport::Ipp {
            address,
            timeout,
            ipp: ipp.clone(),
        })
    }

    /// `transport = "folder"`: `[folder]` (its keys are checked with it).
    fn folder_transport(&self) -> Result<Transport, Finding> {
        match &self.folder {
            Some(f) => Ok(Transport::Folder(f.clone())),
            None => Err(Finding::new(
                "instrument",
                "transport",
                "transport \"folder\" needs a [folder] table with the folder to watch, e.g. \
                 path = \"/srv/cmm-export\""
                    .into(),
            )),
        }
    }
}

impl Resolver<'_> {
    /// Warnings for the flat keys and the transport tables this transport
    /// does not read: they change nothing, and say so.
    fn warn_unused(&mut self, cfg: &Config) {
        let kind = self.kind;
        for key in self.flat.flat_keys() {
            if !self.taken.contains(&key) {
                self.warnings.push(Finding::new(
                    "instrument",
                    key,
                    format!(
                        "is not used by transport \"{kind}\" (and transport keys in \
                         [instrument] are deprecated): remove it"
                    ),
                ));
            }
        }
        for (name, written) in [
            ("serial", cfg.serial.is_some()),
            ("tcp", cfg.tcp.is_some()),
            ("modbus", cfg.modbus.is_some()),
            ("xyz", cfg.xyz.is_some()),
        ] {
            if written && !self.used.contains(&name) {
                let message = match name {
                    "xyz" => "is read only with protocol = \"xyz\": remove it or set the protocol"
                        .to_string(),
                    _ => format!("is not used by transport \"{kind}\": remove it"),
                };
                self.warnings.push(Finding::new(name, "", message));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// The transport of `text` (as `cmm.toml`) with its located warnings,
    /// or the located error.
    fn resolve(text: &str) -> Result<(Transport, Vec<ConfigError>), ConfigError> {
        let origin = Path::new("cmm.toml");
        let cfg = Config::parse(text, origin)?;
        let at = Locator { text, origin };
        let r = cfg.resolve_transport().map_err(|f| f.locate(&at))?;
        let warnings = r.warnings.iter().map(|w| w.locate(&at)).collect();
        Ok((r.transport, warnings))
    }

    fn error(text: &str) -> (Option<usize>, String, String) {
        let e = resolve(text).unwrap_err();
        (e.line, e.key.unwrap_or_default(), e.message)
    }

    fn cmml(acks: bool) -> Line {
        Line::Cmml { acks }
    }

    #[test]
    fn each_transports_table_resolves_to_its_typed_options() {
        let serial = "[instrument]\ntransport = \"serial\"\n[serial]\npath = \"/dev/ttyUSB0\"\nbaud = 9600\nack = \"cumulative\"\n";
        assert_eq!(
            resolve(serial).unwrap(),
            (
                Transport::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 9600,
                    line: cmml(true),
                },
                vec![]
            )
        );
        let tcp = "[instrument]\ntransport = \"tcp-listen\"\n[tcp]\nlisten = \"0.0.0.0:4001\"\ntimeout_ms = 6000\n";
        assert_eq!(
            resolve(tcp).unwrap().0,
            Transport::TcpListen {
                listen: "0.0.0.0:4001".into(),
                idle_timeout: Duration::from_secs(6),
                line: cmml(false),
            }
        );
        let rtu = "[instrument]\ntransport = \"modbus-rtu\"\n[modbus]\npath = \"/dev/ttyS1\"\nbaud = 19200\nparity = \"none\"\nstop_bits = 2\nunit_id = 7\nword_order = \"auto\"\n";
        assert_eq!(
            resolve(rtu).unwrap().0,
            Transport::ModbusRtu {
                path: "/dev/ttyS1".into(),
                baud: 19200,
                parity: Parity::None,
                stop_bits: StopBits::Two,
                modbus: ModbusOptions {
                    unit_id: 7,
                    word_order: WordOrderSetting::Auto,
                    poll: Duration::from_millis(20),
                    timeout: Duration::from_millis(1000),
                },
            }
        );
        let ipp = "[instrument]\ntransport = \"ipp\"\n[ipp]\nplan = \"p.csv\"\naddress = \"cmm:1294\"\ntimeout_ms = 3000\n";
        let Transport::Ipp {
            address, timeout, ..
        } = resolve(ipp).unwrap().0
        else {
            panic!("not ipp");
        };
        assert_eq!(
            (address.as_str(), timeout),
            ("cmm:1294", Duration::from_secs(3))
        );
        let sim = "[instrument]\ntransport = \"simulated\"\n";
        assert_eq!(resolve(sim).unwrap(), (Transport::Simulated, vec![]));
    }

    #[test]
    fn xyz_lists_take_their_format_and_lattice_from_the_xyz_table() {
        let text = "[instrument]\ntransport = \"tcp\"\n[tcp]\naddress = \"gw:4001\"\nprotocol = \"xyz\"\n[xyz]\nformat = \"X{x},Y{y},Z{z}\"\nscale = 0.001\nlattice = [6, 5]\norder = \"serpentine\"\n";
        let (t, warnings) = resolve(text).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        let Transport::Tcp {
            line: Line::Xyz(x), ..
        } = t
        else {
            panic!("{t:?}");
        };
        assert_eq!((x.lattice, x.order), ([6, 5], ScanOrder::Serpentine));
        assert_eq!(x.format.numbers.scale, 0.001);
        assert_eq!(x.format.template.text(), "X{x},Y{y},Z{z}");
        // No lattice: named in [xyz], at the line that asks for point lists.
        let (line, key, m) =
            error("[instrument]\ntransport = \"serial\"\n[serial]\npath = \"/dev/x\"\nprotocol = \"xyz\"\n");
        assert_eq!((line, key.as_str()), (Some(5), "xyz.lattice"), "{m}");
        let (line, key, _) = error(&text.replace("lattice = [6, 5]", "lattice = [1, 5]"));
        assert_eq!((line, key.as_str()), (Some(9), "xyz.lattice"));
    }

    #[test]
    fn a_transport_without_its_device_is_named_in_its_table_at_the_transport_line() {
        for (transport, key) in [
            ("serial", "serial.path"),
            ("modbus-rtu", "modbus.path"),
            ("modbus-tcp", "modbus.address"),
            ("tcp", "tcp.address"),
            ("tcp-listen", "tcp.listen"),
            ("ipp", "ipp.address"),
        ] {
            let text =
                format!("[instrument]\n\ntransport = \"{transport}\"\n[ipp]\nplan = \"p.csv\"\n");
            let (line, k, message) = error(&text);
            let want_line = if transport == "ipp" { 4 } else { 3 };
            assert_eq!((line, k.as_str()), (Some(want_line), key), "{message}");
            assert!(
                message.starts_with(&format!("transport \"{transport}\" needs")),
                "{transport}: {message}"
            );
        }
        // Written in the old flat shape, it is named as the old shape names it.
        let (line, key, _) = error("[instrument]\ntransport = \"serial\"\nbaud = 9600\n");
        assert_eq!((line, key.as_str()), (Some(1), "instrument.path"));
        // With its table, at the table.
        let (line, key, _) = error("[instrument]\ntransport = \"tcp\"\n[tcp]\ntimeout_ms = 9\n");
        assert_eq!((line, key.as_str()), (Some(3), "tcp.address"));
    }

    #[test]
    fn flat_keys_resolve_as_their_table_would_with_a_deprecation_warning_each() {
        let flat = "[instrument]\ntransport = \"serial\"\npath = \"/dev/ttyUSB0\"\nbaud = 9600\nack = \"cumulative\"\nunit_id = 3\n";
        let (t, warnings) = resolve(flat).unwrap();
        let table = "[instrument]\ntransport = \"serial\"\n[serial]\npath = \"/dev/ttyUSB0\"\nbaud = 9600\nack = \"cumulative\"\n";
        assert_eq!(t, resolve(table).unwrap().0);
        let seen: Vec<(Option<usize>, &str)> = warnings
            .iter()
            .map(|w| (w.line, w.key.as_deref().unwrap_or("")))
            .collect();
        assert_eq!(
            seen,
            [
                (Some(3), "instrument.path"),
                (Some(4), "instrument.baud"),
                (Some(5), "instrument.ack"),
                (Some(6), "instrument.unit_id"),
            ]
        );
        assert!(
            warnings[0].message.contains("deprecated"),
            "{}",
            warnings[0]
        );
        assert!(warnings[0].message.contains("[serial]"), "{}", warnings[0]);
        assert!(
            warnings[3]
                .message
                .contains("not used by transport \"serial\""),
            "{}",
            warnings[3]
        );
        // A flat key's bad value is named where it was written.
        let (line, key, _) = error(&flat.replace("9600", "0"));
        assert_eq!((line, key.as_str()), (Some(4), "instrument.baud"));
    }

    #[test]
    fn a_key_given_both_flat_and_in_its_table_is_an_error_at_the_table_key() {
        let text = "[instrument]\ntransport = \"modbus-tcp\"\ntimeout_ms = 500\n[modbus]\naddress = \"plc:502\"\ntimeout_ms = 800\n";
        let (line, key, message) = error(text);
        assert_eq!((line, key.as_str()), (Some(6), "modbus.timeout_ms"));
        assert!(message.contains("instrument.timeout_ms"), "{message}");
        // Different keys the two ways: read, the flat one warned.
        let (t, warnings) = resolve(&text.replace("timeout_ms = 800\n", "")).unwrap();
        let Transport::ModbusTcp { modbus, .. } = t else {
            panic!("{t:?}");
        };
        assert_eq!(modbus.timeout, Duration::from_millis(500));
        assert_eq!(warnings.len(), 1);
    }

    #[test]
    fn a_key_of_another_transport_in_a_shared_table_is_refused_where_it_is_written() {
        for (text, line, key) in [
            (
                "[instrument]\ntransport = \"tcp\"\n[tcp]\naddress = \"gw:1\"\nlisten = \"0.0.0.0:1\"\n",
                5,
                "tcp.listen",
            ),
            (
                "[instrument]\ntransport = \"modbus-tcp\"\n[modbus]\naddress = \"plc:502\"\nparity = \"odd\"\n",
                5,
                "modbus.parity",
            ),
            (
                "[instrument]\ntransport = \"modbus-rtu\"\n[modbus]\npath = \"/dev/x\"\naddress = \"plc:502\"\n",
                5,
                "modbus.address",
            ),
            (
                "[instrument]\ntransport = \"serial\"\n[serial]\npath = \"/dev/x\"\nprotocol = \"xyz\"\nack = \"cumulative\"\n[xyz]\nlattice = [3, 3]\n",
                6,
                "serial.ack",
            ),
        ] {
            let (l, k, m) = error(text);
            assert_eq!((l, k.as_str()), (Some(line), key), "{text}: {m}");
        }
        // An unknown key is the schema's located error.
        let e =
            resolve("[instrument]\ntransport = \"tcp\"\n[tcp]\nadress = \"gw:1\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.key.as_deref()),
            (Some(4), Some("tcp.adress")),
            "{e}"
        );
    }

    #[test]
    fn a_table_the_transport_does_not_read_is_warned_at_its_header() {
        let text = "[instrument]\ntransport = \"simulated\"\n[serial]\npath = \"/dev/x\"\n[xyz]\nlattice = [3, 3]\n";
        let (t, warnings) = resolve(text).unwrap();
        assert_eq!(t, Transport::Simulated);
        let seen: Vec<(Option<usize>, &str)> = warnings
            .iter()
            .map(|w| (w.line, w.key.as_deref().unwrap_or("")))
            .collect();
        assert_eq!(seen, [(Some(3), "serial"), (Some(5), "xyz")]);
    }

    #[test]
    fn the_old_shapes_echo_is_unchanged_and_the_new_one_echoes_its_table() {
        let flat = Config::parse(
            "[instrument]\ntransport = \"serial\"\npath = \"/dev/x\"\n",
            Path::new("cmm.toml"),
        )
        .unwrap();
        let echo = serde_json::to_value(&flat.instrument).unwrap();
        assert_eq!(echo["baud"], 115200);
        assert_eq!(echo["idle_gap_ms"], 2000);
        let table = Config::parse(
            "[instrument]\ntransport = \"serial\"\n[serial]\npath = \"/dev/x\"\n",
            Path::new("cmm.toml"),
        )
        .unwrap();
        let echo = serde_json::to_value(&table).unwrap();
        assert_eq!(
            echo["instrument"],
            serde_json::json!({"name": "cmm-01", "transport": "serial"})
        );
        assert_eq!(echo["serial"], serde_json::json!({"path": "/dev/x"}));
    }
}
