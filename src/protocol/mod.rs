//! Wire protocols shared by the daemon and the simulated CMM.

pub mod cmml;
pub mod modbus_map;
pub mod xyz_format;
