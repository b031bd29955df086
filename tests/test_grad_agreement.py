"""The gradient-agreement diagnostic: fp32 against bf16 / bf16critic on a shipped checkpoint's own transitions."""

from __future__ import annotations

from pathlib import Path

import pytest

from efold_lib.learner import cpu_bf16_units
from efold_lib.training.grad_agreement import agreement_markdown, gradient_agreement

CKPT = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "paper-sparse-seed2" / "checkpoint.pt"


@pytest.fixture(scope="module")
def result() -> dict:
    return gradient_agreement(CKPT, transitions=1024, seed=0)


def test_fp32_row_is_the_measurement_checking_itself(result: dict) -> None:
    row = result["rows"]["fp32"]
    assert row["critic"] == pytest.approx(1.0, abs=1e-12)
    assert row["actor"] == pytest.approx(1.0, abs=1e-12)
    assert row["critic_loss_rel"] == 0.0 and row["actor_loss_rel"] == 0.0
    assert result["epoch"] == 200 and result["transitions"] == 1024


@pytest.mark.skipif(not cpu_bf16_units(), reason="autocast to bf16 needs bf16 units to mean what it measures here")
def test_bf16_bends_the_actor_more_than_the_critic_and_bf16critic_bends_it_less(result: dict) -> None:
    bf16, mixed = result["rows"]["bf16"], result["rows"]["bf16critic"]
    # bf16 does change the arithmetic (a cosine of exactly 1 would mean autocast never ran)
    assert bf16["actor"] < 0.99999 and bf16["critic_loss_rel"] > 0
    # the critic's gradient keeps its direction; the actor's, back-propagated through bf16, bends
    assert bf16["critic"] > 0.999
    assert 0.5 < bf16["actor"] < bf16["critic"]
    # the actor's own forward and backward in fp32 keep more of its gradient, most in its first layer
    assert mixed["actor_first_layer"] > bf16["actor_first_layer"]
    assert mixed["actor"] > bf16["actor"]
    # the critic's step is the same arithmetic in both
    assert mixed["critic"] == pytest.approx(bf16["critic"], abs=1e-9)
    text = agreement_markdown(result)
    assert "| bf16critic |" in text and "epoch 200" in text


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="precisions"):
        gradient_agreement(CKPT, precisions=("fp16",))
    with pytest.raises(ValueError, match="at least 256"):
        gradient_agreement(CKPT, transitions=100)
