"""Every shipped stage reads only the configuration fields its key depends on.

A full mini build with the tracing view (:func:`morfeo_calib.pipeline.view.restricted`
with ``record``): each stage's undeclared reads — fields neither it nor its inputs
declare — are recorded instead of failing; all must be empty. (Builds run with the
strict view anyway; this lists every offender at once.)
"""

from __future__ import annotations

from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store


def test_every_stage_reads_only_what_its_key_depends_on(mini_cfg, tmp_path):
    graph = default_graph()
    store = Store(tmp_path)
    trace: dict[str, set[str]] = {}
    items = plan(mini_cfg, graph, store, nodes=elevation_nodes(mini_cfg), trace=trace)
    run_plan(mini_cfg, items, store, make_executor(workers=2), trace=trace)
    assert set(trace) == set(graph.names())  # every stage ran under the tracer
    offenders = {name: sorted(seen) for name, seen in trace.items() if seen}
    assert offenders == {}
