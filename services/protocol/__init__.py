"""The wire (keys, messages, the codec built from one registry, refusals), the Zenoh bus, and policy weights sync."""
