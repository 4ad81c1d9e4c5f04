"""``devices``: the serial ports and HID devices present, with the device kinds they match."""
from __future__ import annotations

import json

from devices.transports import list_hid_devices, list_serial_ports


def run(args) -> int:
    found = list_serial_ports() + list_hid_devices()
    if args.json:
        for device in found:
            print(json.dumps(device.to_json()))
        return 0
    if not found:
        print("no serial ports or HID devices found")
        return 0
    for device in found:
        print(device.describe())
    return 0
