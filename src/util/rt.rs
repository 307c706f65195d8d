//! The one way a thread of the daemon gets its tokio runtime.
//!
//! Every async component (the Modbus source, the MQTT and PLC sinks, the web
//! server) runs on a thread of its own with a current-thread runtime: a sink
//! that blocks or panics can then never stall acquisition, and no component
//! shares a scheduler with another. Built here so they all get the same
//! drivers (I/O and time) and a failure reads the same everywhere.

/// A current-thread runtime with the I/O and time drivers, for the calling
/// thread. `what` names the component in the error ("the web server").
pub(crate) fn current_thread(what: &str) -> Result<tokio::runtime::Runtime, String> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("{what} has no runtime: {e}"))
}
