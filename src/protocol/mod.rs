//! Wire protocols shared by the daemon and the simulated CMM.

pub mod cmml;
pub mod ipp;
pub mod modbus_map;
pub mod part;
pub mod xyz_format;
