"""The wire (keys, messages, codecs from one registry), the Zenoh bus, and policy weights sync."""
