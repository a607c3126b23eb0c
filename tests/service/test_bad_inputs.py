"""The bad-input corpus (services/bench_inputs.py) against a real gateway with authentication on: every case gets its
4xx and a message naming the problem, and leaves no job, no S3 object and no temporary file; the gateway's peak RSS
grows less than 100 MB over the bombs. Also: every config field has a schema entry. (~60 s: the corpus.)"""
from dataclasses import fields

import pytest
from auth_stack import get, settings_of


@pytest.fixture(scope="session")
def secure_stack(tmp_path_factory, request):
    return get(tmp_path_factory, request.config)


def test_every_config_field_has_a_bounded_schema_entry():
    """A field added to PipelineConfig or ReconConfig without an entry in services/gateway/schema.py fails here:
    the service would otherwise refuse it as unknown (or, worse, take it unchecked)."""
    from hoi.amodal.pipeline import PipelineConfig
    from hoi.splat.reconstruction import ReconConfig
    from services.gateway.schema import LearningRates, PipelineFields, ReconFields

    assert {f.name for f in fields(PipelineConfig)} == set(PipelineFields.model_fields)
    assert {f.name for f in fields(ReconConfig)} == set(ReconFields.model_fields)
    assert set(ReconConfig().lr) == set(LearningRates.model_fields)
    # and every integer or float field has a range: no unbounded number can reach a worker
    for model in (PipelineFields, ReconFields, LearningRates):
        for name, f in model.model_fields.items():
            if f.annotation in (int, float):
                bounds = [type(m).__name__ for m in f.metadata]
                assert any(b in ("Ge", "Gt") for b in bounds) and (any(b in ("Le", "Lt") for b in bounds)
                                                                  or "AfterValidator" in bounds), (model, name)


def test_schema_defaults_are_the_cores():
    from dataclasses import asdict

    from hoi.amodal.pipeline import PipelineConfig
    from hoi.splat.reconstruction import ReconConfig
    from services.gateway.schema import PipelineFields, ReconFields

    assert PipelineFields().model_dump() == asdict(PipelineConfig())
    assert ReconFields().model_dump() == asdict(ReconConfig())


def test_the_corpus_is_refused_and_leaves_nothing(secure_stack):
    from services.bench_inputs import run_corpus

    st = secure_stack
    summary = run_corpus(st.gateway_url, settings_of(st), st.keys["alice"], store=st.store(), tenant="alice",
                         other_tenant="bob", gateway_pid=st.gateway_pid, tmp_dir=str(st.tmp_dir))
    print(f"\n{summary['passed']}/{summary['cases']} cases; gateway peak RSS +{summary['bomb_rss_growth_mb']} MB "
          f"over the bombs (peak {summary['gateway_peak_rss_mb']:.0f} MB)")
    assert summary["cases"] >= 60
    assert not summary["failed"], "\n".join(f"{r['case']}: {r['status']} (expected {r['expected']}) "
                                            f"{r['detail'][:200]} {r['left_behind']}" for r in summary["failed"])
    assert summary["bomb_rss_growth_mb"] is not None and summary["bomb_rss_growth_mb"] < 100
    # every s3:// refusal has one and the same text: the answer says nothing about what exists
    texts = {r["detail"] for r in summary["rows"] if r["case"].startswith("s3 input") and "HOI_" not in r["detail"]}
    assert len(texts) == 1, texts
