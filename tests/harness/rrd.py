"""Reading a Rerun recording back: its chunks per entity, and the rows of one component in step order."""
from __future__ import annotations

from collections import defaultdict

import numpy as np

STEPS = list(range(101))  # sampling steps 0..100 of the 10 s paper run
NS = 1_000_000_000


def read_chunks(path, store=None):
    """entity path -> list of (record batch, is_static) of the recording (or given) store."""
    from rerun.chunk import RrdReader  # only the tests that read a recording need rerun
    reader = RrdReader(path)
    out = defaultdict(list)
    for c in reader.stream(store=store).to_chunks():
        out[c.entity_path].append((c.to_record_batch(), c.is_static))
    return out


def temporal(chunks, entity, component):
    """Rows of `component` on `entity` over all temporal chunks: {timeline: values}, [values]."""
    index, values = defaultdict(list), []
    for rb, static in chunks[entity]:
        if static or component not in rb.schema.names:
            continue
        for name in ("step", "tick", "sim_time"):
            if name in rb.schema.names:
                col = rb.column(name)
                index[name] += [v.value if hasattr(v, "value") else v for v in col.cast("int64").to_pylist()] \
                    if name == "sim_time" else col.to_pylist()
        values += rb.column(component).to_pylist()
    order = np.argsort(index["step"], kind="stable")
    return {k: [v[o] for o in order] for k, v in index.items()}, [values[o] for o in order]


def assert_one_row_per_step(chunks, entity, component, delta):
    """`component` on `entity` has one row at every step of the paper run, at sim_time k * delta."""
    idx, vals = temporal(chunks, entity, component)
    assert idx["step"] == STEPS, f"{entity} {component}: steps {idx['step'][:5]}..."
    assert len(vals) == len(STEPS)
    assert idx["sim_time"] == [round(k * delta * NS) for k in STEPS], f"{entity}: sim_time"
    return idx, vals
