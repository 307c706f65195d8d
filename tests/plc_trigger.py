"""The PLC of the trigger handshake (docs/plc-map.md), played by the
independent Modbus client pymodbus (PyPI): writes a serial and the trigger
to the daemon's [plc] server, reads register 100 back, and tries writes the
map refuses. Prints what happened as JSON for tests/trigger.rs. Exit 3
(with the reason on stderr) when pymodbus cannot be imported.

Usage: plc_trigger.py HOST PORT SERIAL"""

import json
import sys

try:
    from pymodbus.client import ModbusTcpClient
except Exception as e:
    print(f"cannot import pymodbus: {e!r}", file=sys.stderr)
    sys.exit(3)


def serial_registers(serial):
    b = serial.encode("ascii").ljust(32, b"\0")
    return [b[2 * k] << 8 | b[2 * k + 1] for k in range(16)]


def outcome(rr):
    if rr.isError():
        return {"exception": getattr(rr, "exception_code", None)}
    return {"ok": True}


def main(host, port, serial):
    c = ModbusTcpClient(host, port=int(port), timeout=5)
    if not c.connect():
        print(f"cannot connect to {host}:{port}", file=sys.stderr)
        sys.exit(1)
    out = {}
    # A write to a read-only register (the state) and one that runs from
    # 99 into the trigger register: both refused whole.
    out["read_only"] = outcome(c.write_register(4, 1))
    out["straddling"] = outcome(c.write_registers(99, [0, 1]))
    # A serial that is no serial (a space): refused, nothing stored.
    out["bad_serial"] = outcome(c.write_registers(100, [1] + serial_registers("SN 9")))
    # The handshake: serial, then 1 into register 100 (FC 16, then FC 06).
    out["serial"] = outcome(c.write_registers(101, serial_registers(serial)))
    out["trigger"] = outcome(c.write_register(100, 1))
    rr = c.read_holding_registers(100, count=17)
    out["after"] = None if rr.isError() else list(rr.registers)
    # A second trigger while the first is measured: busy.
    out["busy"] = outcome(c.write_register(100, 1))
    c.close()
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(*sys.argv[1:4])
