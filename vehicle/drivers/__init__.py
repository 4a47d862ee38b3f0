"""Device drivers: one file per device, pure parse/encode of its wire format plus a thin pyserial class."""
