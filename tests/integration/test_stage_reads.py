"""Every shipped stage reads only the configuration fields its key depends on.

A full mini build with the tracing view (:func:`morfeo_calib.pipeline.view.restricted`
with ``record``): each stage's undeclared reads — fields neither it nor its inputs
declare — are recorded instead of failing; all must be empty. (Builds run with the
strict view anyway; this lists every offender at once.) The build is the session's
``full_build`` (shared with the HO-chain checks).
"""

from __future__ import annotations

from morfeo_calib.pipeline.registry import default_graph


def test_every_stage_reads_only_what_its_key_depends_on(full_build):
    graph = default_graph()
    _, items, report, trace = full_build
    assert len(report.computed) == len(items)  # a build from an empty store: all ran
    assert set(trace) == set(graph.names())  # every stage ran under the tracer
    offenders = {name: sorted(seen) for name, seen in trace.items() if seen}
    assert offenders == {}
