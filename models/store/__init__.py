"""Files the runtime reads and writes: verified artifacts (no pickle), their plain-array serialisation, atomic
writes, names that become paths."""
