"""Tests of the hardware description: presets, validation, occupancy, TOML round trip."""

import dataclasses

import pytest

from cachemodel.hardware import (
    FURY_X,
    PRESETS,
    RX_480,
    CacheConfig,
    DramConfig,
    GpuConfig,
    LdsConfig,
    load_hardware,
)


def _l1(**over):
    kw = dict(name="L1", size_bytes=16384, line_bytes=64, ways=4)
    kw.update(over)
    return CacheConfig(**kw)


def test_fury_x_values():
    g = FURY_X
    assert (g.cus, g.simds_per_cu, g.wave_size, g.waves_per_simd) == (64, 4, 64, 10)
    assert (g.vgprs_per_simd, g.vgpr_granule, g.valu_cycles) == (256, 4, 4)
    assert g.clock_hz == 1_050_000_000
    assert (g.lds.size_bytes, g.lds.banks, g.lds.bank_bytes) == (65536, 32, 4)
    assert (g.l1.size_bytes, g.l1.line_bytes, g.l1.ways, g.l1.sets) == (16384, 64, 4, 64)
    assert (g.l1.replacement, g.l1.write_policy, g.l1.write_allocate) == ("lru", "write-through", False)
    assert (g.scalar.size_bytes, g.scalar.shared_by_cus) == (16384, 4)
    assert g.n_scalar_caches == 16
    assert (g.l2.size_bytes, g.l2.slices, g.l2.ways, g.l2.line_bytes) == (2 << 20, 16, 16, 64)
    assert g.l2.sets == 2048 and g.l2.write_policy == "write-back"
    # GPU-STREAM 2.0 Triad on a Fury X (the achievable rate, not the 512 GB/s peak)
    assert g.dram.bandwidth_bytes_per_s == 442_069_000_000
    assert g.waves_per_cu == 40
    # load-to-use totals: the measured L1 hit, the L2 and DRAM estimates, in order
    assert (g.l1.latency_cycles, g.l2.latency_cycles, g.dram.latency_cycles) == (190, 320, 450)
    assert g.pipeline.ta_addresses_per_cycle == 4
    # CLRX's GCN3 rates on a 1/16-DP part: full rate, quarter-rate multiplies, DPFACTOR 8 for 64-bit shifts
    i = g.issue
    assert (i.valu, i.valu_mul32, i.valu_mad64, i.valu_trans, i.valu_fma32) == (4, 16, 16, 16, 16)
    assert (i.valu_shift64, i.valu_dp, i.valu_dp_mul) == (32, 32, 64)
    assert (i.salu, i.salu_saveexec, i.branch, i.cbranch_untaken, i.stall_valu_salu) == (4, 8, 16, 4, 16)


def test_second_preset_differs():
    assert RX_480.cus == 36 and RX_480.clock_hz == 1_266_000_000
    assert RX_480.dram.bandwidth_bytes_per_s == 221_035_000_000  # the Fury X's achievable share of 256 GB/s
    assert RX_480.l2.size_bytes == 2 << 20 and RX_480.l2.slices == 8
    assert set(PRESETS) == {"fury-x", "rx-480"}
    assert load_hardware("rx-480") is RX_480


@pytest.mark.parametrize("vgprs, per_simd", [
    (1, 10), (24, 10), (25, 9), (28, 9), (32, 8), (36, 7), (40, 6), (48, 5),
    (64, 4), (65, 3), (84, 3), (85, 2), (128, 2), (129, 1), (256, 1),
])
def test_occupancy_vgpr_rule(vgprs, per_simd):
    # GCN: VGPRs rounded up to 4, floor(256 / rounded) waves per SIMD, at most 10.
    assert FURY_X.occupancy(vgprs, 0) == 4 * per_simd


def test_occupancy_lds_and_workgroups():
    # 32 KB per one-wave workgroup: two workgroups fit in 64 KB.
    assert FURY_X.occupancy(16, 32 * 1024) == 2
    # 100 bytes round up to one 512-byte granule: 128 workgroups by LDS, but
    # only 40 wave slots.
    assert FURY_X.occupancy(16, 100) == 40
    # 3 x 21845 B fit in 64 KB, but the allocation rounds up to 22016 B: 2 fit.
    assert FURY_X.occupancy(16, 21845) == 2
    assert FURY_X.occupancy(16, 21504) == 3  # 42 granules exactly
    # A workgroup limit, where a configuration sets one, caps one-wave workgroups.
    assert dataclasses.replace(FURY_X, max_workgroups_per_cu=16).occupancy(16, 0) == 16
    # 4-wave workgroups, 16 KB each: 4 workgroups by LDS -> 16 waves.
    assert FURY_X.occupancy(16, 16 * 1024, waves_per_workgroup=4) == 16
    # 4-wave workgroups at 128 VGPRs: 8 waves per CU by VGPRs -> 2 workgroups.
    assert FURY_X.occupancy(128, 0, waves_per_workgroup=4) == 8
    # 10-wave workgroups at 24 VGPRs: 40 slots -> 4 workgroups.
    assert FURY_X.occupancy(24, 0, waves_per_workgroup=10) == 40
    # 16 waves of 84 VGPRs (12 fit) can never be resident.
    with pytest.raises(ValueError, match="does not fit"):
        FURY_X.occupancy(84, 0, waves_per_workgroup=16)


@pytest.mark.parametrize("args, msg", [
    ((0, 0), "vgprs_per_lane"),
    ((257, 0), "vgprs_per_lane"),
    ((32, 65537), "lds_bytes_per_workgroup"),
    ((32, -1), "lds_bytes_per_workgroup"),
    ((32, 0, 0), "waves_per_workgroup"),
    ((32.0, 0), "vgprs_per_lane"),
])
def test_occupancy_rejects_bad_input(args, msg):
    with pytest.raises(ValueError, match=msg):
        FURY_X.occupancy(*args)


@pytest.mark.parametrize("over, msg", [
    (dict(size_bytes=16384 + 64), "sets \\* ways \\* line_bytes"),
    (dict(size_bytes=3 * 4 * 64), "sets = .* power of two"),
    (dict(ways=0), "ways must be >= 1"),
    (dict(line_bytes=48, size_bytes=48 * 4 * 64), "line_bytes must be a power of two"),
    (dict(replacement="plru"), "replacement must be one of"),
    (dict(write_policy="write-around"), "write_policy must be one of"),
    (dict(write_policy="write-back", write_allocate=False), "not supported"),
    (dict(write_allocate=True), "not supported"),
    (dict(slices=3), "slices \\(3\\) must divide sets"),
    (dict(shared_by_cus=0), "shared_by_cus must be >= 1"),
    (dict(latency_cycles=-1), "latency_cycles must be >= 0"),
    (dict(ways=True), "ways must be an integer"),
    (dict(name=""), "name must be a non-empty string"),
])
def test_cache_config_rejects(over, msg):
    with pytest.raises(ValueError, match=msg):
        _l1(**over)


def test_cache_config_sets():
    assert _l1().sets == 64
    assert _l1(ways=1).sets == 256
    assert _l1(line_bytes=128, ways=16).sets == 8
    assert _l1().line_shift == 6


def test_other_configs_reject():
    with pytest.raises(ValueError, match="banks must be a power of two"):
        LdsConfig(size_bytes=65536, banks=31, bank_bytes=4, alloc_granule_bytes=512,
                  latency_cycles=64)
    with pytest.raises(ValueError, match="bandwidth_bytes_per_s must be >= 1"):
        DramConfig(bandwidth_bytes_per_s=0, latency_cycles=400)
    with pytest.raises(ValueError, match="vgpr_granule"):
        dataclasses.replace(FURY_X, vgpr_granule=3)
    with pytest.raises(ValueError, match="scalar.shared_by_cus"):
        dataclasses.replace(FURY_X, cus=62)
    with pytest.raises(ValueError, match="GpuConfig.l1 must be a CacheConfig"):
        dataclasses.replace(FURY_X, l1=FURY_X.dram)


@pytest.mark.parametrize("gpu", [FURY_X, RX_480], ids=lambda g: g.name)
def test_toml_round_trip(tmp_path, gpu):
    path = tmp_path / "gpu.toml"
    path.write_text(gpu.to_toml())
    loaded = load_hardware(path)
    assert loaded == gpu
    assert GpuConfig.from_dict(gpu.to_dict()) == gpu


def test_toml_edited_values(tmp_path):
    text = FURY_X.to_toml().replace('name = "fury-x"', 'name = "half-fury"').replace(
        "cus = 64", "cus = 32")
    path = tmp_path / "half.toml"
    path.write_text(text)
    g = load_hardware(str(path))
    assert g.name == "half-fury" and g.cus == 32 and g.l1 == FURY_X.l1


def test_unknown_and_missing_keys():
    d = FURY_X.to_dict()
    d["l2"]["colour"] = "red"
    with pytest.raises(ValueError, match="unknown key\\(s\\) l2.colour"):
        GpuConfig.from_dict(d)
    d = FURY_X.to_dict()
    d["turbo"] = True
    with pytest.raises(ValueError, match="unknown key\\(s\\) turbo"):
        GpuConfig.from_dict(d)
    d = FURY_X.to_dict()
    del d["dram"]["latency_cycles"]
    with pytest.raises(ValueError, match="missing key\\(s\\) dram.latency_cycles"):
        GpuConfig.from_dict(d)


def test_load_hardware_errors(tmp_path):
    with pytest.raises(ValueError, match="neither a preset"):
        load_hardware("fury-z")
    bad = tmp_path / "bad.toml"
    bad.write_text("cus = = 3\n")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_hardware(bad)
    invalid = tmp_path / "invalid.toml"
    invalid.write_text(FURY_X.to_toml().replace("ways = 4", "ways = 3", 1))
    with pytest.raises(ValueError, match="sets \\* ways \\* line_bytes"):
        load_hardware(invalid)


def _check_table_is_optional(tmp_path, table: str, default) -> str:
    """Check that FURY_X's TOML cut before its ``[table]`` (an older file) loads with ``default`` there.

    Args:
        tmp_path: where the cut file is written.
        table: the TOML table (and the GpuConfig field) that older files lack.
        default: what the loaded configuration must hold in its place.

    Returns:
        The whole TOML text, for the test's further checks.
    """
    text = FURY_X.to_toml()
    assert f"[{table}]" in text
    old = tmp_path / "old.toml"
    old.write_text(text.split(f"[{table}]")[0])
    assert getattr(load_hardware(old), table) == default
    return text


def test_pipeline_table_is_optional_for_older_files_and_validated(tmp_path):
    from cachemodel.hardware import FURY_X_PIPELINE, PipelineConfig

    _check_table_is_optional(tmp_path, "pipeline", FURY_X_PIPELINE)
    d = FURY_X.to_dict()
    del d["pipeline"]["l1_miss_limit"]
    with pytest.raises(ValueError, match="missing key\\(s\\) pipeline.l1_miss_limit"):
        GpuConfig.from_dict(d)
    with pytest.raises(ValueError, match="l2_interleave_bytes must be a power of two"):
        PipelineConfig(l2_interleave_bytes=300)
    with pytest.raises(ValueError, match="l1_miss_limit must be >= 1"):
        PipelineConfig(l1_miss_limit=0)


def test_issue_table_is_optional_and_a_retired_key_is_refused_with_its_replacement(tmp_path):
    from cachemodel.hardware import FURY_X_ISSUE, IssueConfig

    text = _check_table_is_optional(tmp_path, "issue", FURY_X_ISSUE)
    retired = tmp_path / "retired.toml"
    retired.write_text(text.replace("ta_addresses_per_cycle = 4", "ta_bytes_per_cycle = 64"))
    with pytest.raises(ValueError, match="pipeline.ta_bytes_per_cycle was replaced by pipeline.ta_addresses_per_cycle"):
        load_hardware(retired)
    with pytest.raises(ValueError, match="IssueConfig.valu must be >= 0"):
        IssueConfig(valu=-4)
    assert IssueConfig.unit("valu_dp") == "valu" and IssueConfig.unit("smem_x8") == "salu"
    assert IssueConfig.unit("waitcnt") == ""


def test_dotted_paths_get_and_replace_values():
    from cachemodel.hardware import UNCERTAIN

    assert FURY_X.get("l2.latency_cycles") == 320
    g = FURY_X.with_value("pipeline.l1_miss_limit", 32)
    assert g.pipeline.l1_miss_limit == 32 and g.l2 == FURY_X.l2 and FURY_X.pipeline.l1_miss_limit == 64
    for path in UNCERTAIN:
        assert isinstance(FURY_X.get(path), int)
    with pytest.raises(ValueError, match="no field"):
        FURY_X.get("l2.colour")
    with pytest.raises(ValueError, match="no field"):
        FURY_X.with_value("turbo", 1)


@pytest.mark.parametrize("sgprs,waves", [(0, 40), (80, 40), (88, 36), (100, 32), (102, 28)])
def test_occupancy_by_sgprs_follows_gfx8(sgprs, waves):
    # LLVM's AMDGPU backend on GFX8: 800 SGPRs a SIMD, 80 -> 10, 88 -> 9, 100 -> 8 waves a SIMD
    assert FURY_X.occupancy(24, 0, 1, sgprs) == waves
    with pytest.raises(ValueError, match="sgprs_per_wave"):
        FURY_X.occupancy(24, 0, 1, 900)


def test_occupancy_limits_name_what_sets_the_occupancy():
    # 57 VGPRs (16 waves a CU), 51 SGPRs (15 a SIMD: 40, the wave slots), 16 KB of LDS a one-wave workgroup (4)
    lim = FURY_X.occupancy_limits(57, 16384, 1, 51)
    assert lim == {"wave slots": 40, "VGPRs": 16, "SGPRs": 40, "LDS": 4, "workgroups": 40}
    assert FURY_X.occupancy(57, 16384, 1, 51) == min(lim.values()) == 4
    # two-wave workgroups count in whole workgroups
    assert FURY_X.occupancy_limits(100, 0, 2)["VGPRs"] == 8 and "LDS" not in FURY_X.occupancy_limits(100, 0, 2)
