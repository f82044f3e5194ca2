"""Parameter accounting of the `paper` preset (built on the meta device) against the paper's table (App. D)."""

import pandas as pd
import pytest

from oawam_lite.config import get_config
from oawam_lite.params import build_meta, lora_count, module_counts, parameter_table
from oawam_lite.paths import paper_tables_dir


@pytest.fixture(scope="module")
def paper_counts():
    cfg = get_config("paper")
    return module_counts(build_meta(cfg), cfg)


def _close(measured: int, expected_m: float, rel: float = 0.05) -> bool:
    return abs(measured / 1e6 - expected_m) <= rel * expected_m


def test_paper_preset_modules_match_the_papers_table(paper_counts):
    c = paper_counts
    assert _close(c["trunk"], 7000.0), c["trunk"]  # Chameleon-7B with lm_head
    assert _close(c["slot_adapter"], 18.0), c["slot_adapter"]  # measured 18.10M
    assert _close(c["world_head"], 5.4), c["world_head"]  # measured 5.53M
    assert _close(c["action_head"], 22.0), c["action_head"]  # measured 22.4M
    assert _close(c["lora"], 80.0), c["lora"]  # measured 79.95M
    # f_addr 512->128->32 and f_cnt 540->512->256 (App. C widths) give 0.478M; the paper rounds it to "0.4M"
    widths = (512 * 128 + 128 + 128 * 32 + 32) + (540 * 512 + 512 + 512 * 256 + 256)
    assert c["f_addr_f_cnt"] == widths and _close(c["f_addr_f_cnt"], 0.48)
    # the role attention's design is the kit's (the paper gives only "1.2M"): key map 4096->256 + 4 queries
    assert _close(c["role_attention"], 1.2, rel=0.15), c["role_attention"]
    stage2 = sum(v for k, v in c.items() if k != "trunk")
    assert _close(stage2, 127.0), stage2


def test_lora_is_r32_on_seven_projections_of_32_layers():
    cfg = get_config("paper")
    per_layer = 32 * (4 * (4096 + 4096) + 2 * (4096 + 11008) + (11008 + 4096))
    assert lora_count(cfg) == 32 * per_layer == 79_953_920


def test_parameter_table_labels_the_papers_numbers():
    df = parameter_table(get_config("debug"))
    assert {"module", "measured_M", "paper_M"} <= set(df.columns)
    assert "paper" in df.attrs["source"]
    paper = pd.read_csv(paper_tables_dir() / "parameters.csv")
    assert set(paper["module"]) <= set(df["module"])
    row = df[df["module"].str.startswith("slot adapter")].iloc[0]
    assert row["paper_M"] == 18.0 and row["measured_M"] < 1.0  # debug is tiny; the paper's column stays the paper's
