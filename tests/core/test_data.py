"""Dataset files: exact round trips, validation with messages naming the field, atomic writes."""

from __future__ import annotations

import os
import re
import stat

import numpy as np
import pytest
import xarray as xr

import bayes_rmab.core.data as data_module
from bayes_rmab.core.data import FORMAT_VERSION, RMABDataset, load_dataset, save_dataset
from bayes_rmab.core.problem import RMAB, Trajectories

N_ARMS, N_STATES, N_FEATURES = 6, 3, 2

OPTIONAL_FIELDS = ("arm_ids", "state_names", "risk_groups", "features", "feature_names", "true_rewards")


def make_problem(n_arms=N_ARMS, n_states=N_STATES, budget=2, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    transitions = rng.random((n_arms, n_states, 2, n_states)) + 0.05
    transitions = (transitions / transitions.sum(-1, keepdims=True)).astype(dtype)
    return RMAB(transitions, budget, 0.95)


def make_trajectories(problem, n_trajectories=3, horizon=5, seed=1, allow_over_budget=False):
    rng = np.random.default_rng(seed)
    shape = (n_trajectories, horizon, problem.n_arms)
    states = rng.integers(0, problem.n_states, size=shape)
    actions = np.zeros(shape, dtype=np.int64)
    for j in range(n_trajectories):
        for h in range(horizon):
            actions[j, h, rng.choice(problem.n_arms, size=problem.budget, replace=False)] = 1
    if allow_over_budget:
        actions[0, 0] = 1
    return Trajectories(states, actions, allow_over_budget=allow_over_budget)


def full_fields(seed=2):
    rng = np.random.default_rng(seed)
    return dict(
        arm_ids=[f"beneficiary-{i:03d}" for i in range(N_ARMS)],
        state_names=["engaging", "wavering", "dropped out"],
        risk_groups=["höchstes Risiko", "低风险", "low", "low", "ñandú", "high 🩺"],
        features=rng.normal(size=(N_ARMS, N_FEATURES)),
        feature_names=["age", "gestational week"],
        true_rewards=rng.random((N_ARMS, N_STATES)),
        attrs={
            "expert": "soft Whittle policy on the true rewards, temperature 0.1",
            "seed": 7,
            "temperature": 0.1,
            "note": "données synthétiques — ✓",
            "empty": "",
            "negative": -3,
        },
    )


def make_dataset(problem=None, trajectories=None, **fields):
    problem = make_problem() if problem is None else problem
    trajectories = make_trajectories(problem) if trajectories is None else trajectories
    return RMABDataset(problem, trajectories, **fields)


def assert_same_dataset(got: RMABDataset, want: RMABDataset):
    np.testing.assert_array_equal(got.problem.transitions, want.problem.transitions)
    assert got.problem.transitions.dtype == want.problem.transitions.dtype
    assert (got.problem.budget, got.problem.discount) == (want.problem.budget, want.problem.discount)
    np.testing.assert_array_equal(got.trajectories.states, want.trajectories.states)
    np.testing.assert_array_equal(got.trajectories.actions, want.trajectories.actions)
    assert got.trajectories.allow_over_budget == want.trajectories.allow_over_budget
    for name in OPTIONAL_FIELDS:
        got_value, want_value = getattr(got, name), getattr(want, name)
        if want_value is None:
            assert got_value is None, name
        else:
            assert got_value is not None, name
            assert got_value.dtype.kind == want_value.dtype.kind, name
            np.testing.assert_array_equal(got_value, want_value, err_msg=name)
    assert got.attrs == want.attrs
    for key, value in want.attrs.items():
        assert type(got.attrs[key]) is type(value), key


def directory_listing(directory):
    return sorted(os.listdir(directory))


# --- round trips ------------------------------------------------------------------------------------


def test_round_trip_without_optional_fields(tmp_path):
    dataset = make_dataset()
    path = save_dataset(dataset, tmp_path / "plain.nc")
    assert path == tmp_path / "plain.nc"
    loaded = load_dataset(path)
    assert_same_dataset(loaded, dataset)
    assert loaded.attrs == {}
    assert directory_listing(tmp_path) == ["plain.nc"]


def test_round_trip_with_every_optional_field(tmp_path):
    dataset = make_dataset(**full_fields())
    loaded = load_dataset(save_dataset(dataset, tmp_path / "full.nc"))
    assert_same_dataset(loaded, dataset)
    assert loaded.risk_groups.tolist() == ["höchstes Risiko", "低风险", "low", "low", "ñandú", "high 🩺"]
    assert loaded.attrs["note"] == "données synthétiques — ✓"


@pytest.mark.parametrize("name", OPTIONAL_FIELDS)
def test_round_trip_with_each_optional_field_alone(tmp_path, name):
    fields = full_fields()
    only = {name: fields[name]}
    if name == "feature_names":
        only["features"] = fields["features"]
    dataset = make_dataset(**only)
    assert_same_dataset(load_dataset(save_dataset(dataset, tmp_path / f"{name}.nc")), dataset)


@pytest.mark.parametrize(
    "arm_ids",
    [
        [10, 20, 30, 40, 50, 60],
        np.array([5, 4, 3, 2, 1, 0], dtype=np.int32),
        [2**40, -1, 0, 7, 8, 9],
        np.array(["a", "b", "c", "d", "e", "f"]),
        ["", "ü", "日本", "x y", "0", "1"],
    ],
)
def test_round_trip_arm_ids(tmp_path, arm_ids):
    dataset = make_dataset(arm_ids=arm_ids)
    loaded = load_dataset(save_dataset(dataset, tmp_path / "ids.nc"))
    assert_same_dataset(loaded, dataset)
    assert loaded.arm_ids.tolist() == list(np.asarray(arm_ids).tolist())


def test_integer_arm_ids_stay_integers(tmp_path):
    loaded = load_dataset(save_dataset(make_dataset(arm_ids=range(100, 106)), tmp_path / "ids.nc"))
    assert np.issubdtype(loaded.arm_ids.dtype, np.integer)
    assert loaded.arm_ids.tolist() == list(range(100, 106))


def test_round_trip_features_without_names(tmp_path):
    dataset = make_dataset(features=np.arange(12.0).reshape(N_ARMS, 2))
    loaded = load_dataset(save_dataset(dataset, tmp_path / "features.nc"))
    assert_same_dataset(loaded, dataset)
    assert loaded.feature_names is None


def test_round_trip_over_budget_logs(tmp_path):
    problem = make_problem()
    dataset = make_dataset(problem, make_trajectories(problem, allow_over_budget=True))
    loaded = load_dataset(save_dataset(dataset, tmp_path / "over.nc"))
    assert loaded.trajectories.allow_over_budget
    assert loaded.trajectories.actions[0, 0].sum() == N_ARMS
    assert_same_dataset(loaded, dataset)


def test_round_trip_keeps_float32_transitions(tmp_path):
    dataset = make_dataset(make_problem(dtype=np.float32))
    loaded = load_dataset(save_dataset(dataset, tmp_path / "f32.nc"))
    assert loaded.problem.transitions.dtype == np.float32
    assert_same_dataset(loaded, dataset)


def test_loaded_trajectories_are_bound_to_the_problem(tmp_path):
    loaded = load_dataset(save_dataset(make_dataset(), tmp_path / "d.nc"))
    assert (loaded.trajectories.n_states, loaded.trajectories.budget) == (N_STATES, 2)


def test_round_trip_through_xarray_without_a_file():
    dataset = make_dataset(**full_fields())
    assert_same_dataset(RMABDataset.from_xarray(dataset.to_xarray()), dataset)


def test_file_layout(tmp_path):
    path = save_dataset(make_dataset(**full_fields()), tmp_path / "d.nc")
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        assert ds["transitions"].dims == ("arm", "state", "action", "next_state")
        assert ds["states"].dims == ("trajectory", "time", "arm")
        assert ds["actions"].dims == ("trajectory", "time", "arm")
        assert ds["risk_group"].dims == ("arm",)
        assert ds["features"].dims == ("arm", "feature")
        assert ds["true_rewards"].dims == ("arm", "state")
        sizes = dict(arm=N_ARMS, state=N_STATES, action=2, next_state=N_STATES, trajectory=3, time=5, feature=2)
        assert dict(ds.sizes) == sizes
        assert ds["arm"].values.tolist() == [f"beneficiary-{i:03d}" for i in range(N_ARMS)]
        assert ds["state"].values.tolist() == ["engaging", "wavering", "dropped out"]
        assert ds["next_state"].values.tolist() == ["engaging", "wavering", "dropped out"]
        assert ds["feature"].values.tolist() == ["age", "gestational week"]
        assert ds.attrs["format"] == FORMAT_VERSION == "bayes-rmab-dataset/1"
        assert ds.attrs["budget"] == 2 and ds.attrs["discount"] == 0.95 and ds.attrs["allow_over_budget"] == 0
        assert ds.attrs["seed"] == 7
        # labelled selection works as an xarray user expects
        assert float(ds["true_rewards"].sel(arm="beneficiary-002", state="wavering")) == pytest.approx(
            full_fields()["true_rewards"][2, 1]
        )


def test_to_xarray_returns_writable_copies():
    dataset = make_dataset(**full_fields())
    ds = dataset.to_xarray()
    states_before = dataset.trajectories.states.copy()
    ds["states"].values[...] = 0
    ds["risk_group"].values[0] = "changed"
    np.testing.assert_array_equal(dataset.trajectories.states, states_before)
    assert dataset.risk_groups[0] == "höchstes Risiko"


def test_from_xarray_accepts_transposed_variables():
    dataset = make_dataset(**full_fields())
    ds = dataset.to_xarray()
    ds["states"] = ds["states"].transpose("arm", "time", "trajectory")
    ds["transitions"] = ds["transitions"].transpose("next_state", "action", "state", "arm")
    assert_same_dataset(RMABDataset.from_xarray(ds), dataset)


def test_from_xarray_does_not_modify_its_input():
    ds = make_dataset(**full_fields()).to_xarray()
    before = ds.copy(deep=True)
    RMABDataset.from_xarray(ds)
    xr.testing.assert_identical(ds, before)


# --- construction: shapes and types of the optional fields ------------------------------------------


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(risk_groups=["a"] * 5), "risk_groups has 5 entries but the problem has N=6 arms"),
        (dict(arm_ids=list(range(7))), "arm_ids has 7 entries but the problem has N=6 arms"),
        (dict(state_names=["a", "b"]), "state_names has 2 entries but the problem has M=3 states"),
        (dict(features=np.zeros((5, 2))), "features has 5 rows but the problem has N=6 arms"),
        (dict(features=np.zeros(6)), "features must have shape (N, F); got shape (6,)"),
        (
            dict(features=np.zeros((6, 2)), feature_names=["x"]),
            "feature_names has 1 entries but features has F=2 columns",
        ),
        (dict(feature_names=["x"]), "feature_names is given but features is None"),
        (dict(true_rewards=np.zeros((6, 2))), "true_rewards has shape (6, 2) but the problem has (N, M) = (6, 3)"),
        (dict(true_rewards=np.zeros(6)), "true_rewards must have shape (N, M); got shape (6,)"),
        (dict(risk_groups=[["a"] * 6]), "risk_groups must be one-dimensional; got shape (1, 6)"),
    ],
)
def test_optional_field_shapes_are_checked(fields, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_dataset(**fields)


@pytest.mark.parametrize(
    "fields, message",
    [
        (
            dict(arm_ids=["a", "b", "c", "a", "d", "c"]),
            "arm_ids must be unique; 'a' appears 2 times (2 values like this)",
        ),
        (dict(arm_ids=[1, 1, 1, 2, 3, 4]), "arm_ids must be unique; 1 appears 3 times"),
        (dict(state_names=["x", "y", "y"]), "state_names must be unique; 'y' appears 2 times"),
        (dict(features=np.zeros((6, 2)), feature_names=["f", "f"]), "feature_names must be unique; 'f'"),
    ],
)
def test_labels_must_be_unique(fields, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_dataset(**fields)


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(arm_ids=["a", 1, "b", 2, "c", 3]), "arm_ids must be strings or integers; got dtype object"),
        (dict(arm_ids=np.linspace(0, 1, 6)), "arm_ids must be strings or integers; got dtype float64"),
        (dict(arm_ids=[True, False] * 3), "arm_ids must be strings or integers"),
        (dict(state_names=[0, 1, 2]), "state_names must be strings; got dtype object"),
        (dict(risk_groups=np.arange(6)), "risk_groups must be strings; got dtype int64"),
        (dict(risk_groups=["a", None, "b", "c", "d", "e"]), "risk_groups must be strings"),
        (dict(features=np.full((6, 2), "1.0")), "features must be a real-valued numeric array; got dtype <U3"),
    ],
)
def test_label_and_array_types_are_checked(fields, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_dataset(**fields)


@pytest.mark.parametrize("name, shape", [("features", (N_ARMS, 2)), ("true_rewards", (N_ARMS, N_STATES))])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_arrays_are_named(name, shape, value):
    array = np.zeros(shape)
    array[4, 1] = value
    with pytest.raises(ValueError, match=re.escape(f"{name}[4, 1] = {value!r} is not finite (1 entries like this)")):
        make_dataset(**{name: array})


@pytest.mark.parametrize(
    "attrs, message",
    [
        ({"budget": 3}, "attrs key 'budget' is reserved"),
        ({"format": "x"}, "attrs key 'format' is reserved"),
        ({"discount": 0.5}, "attrs key 'discount' is reserved"),
        ({"allow_over_budget": 1}, "attrs key 'allow_over_budget' is reserved"),
        ({"flag": True}, "attrs['flag'] = True is a bool, which NetCDF cannot store"),
        ({"list": [1, 2]}, "attrs['list'] must be a str, int or float; got list"),
        ({"none": None}, "attrs['none'] must be a str, int or float; got NoneType"),
        ({3: "x"}, "attrs keys must be non-empty strings; got 3"),
        ({"": "x"}, "attrs keys must be non-empty strings; got ''"),
        ({"_FillValue": 0}, "attrs key '_FillValue' starts with '_'"),
        ({"huge": 2**70}, "attrs['huge'] = 1180591620717411303424 does not fit in a 64-bit integer"),
    ],
)
def test_attrs_are_checked(attrs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_dataset(attrs=attrs)


def test_attrs_must_be_a_dict():
    with pytest.raises(TypeError, match="attrs must be a dict"):
        make_dataset(attrs=[("a", 1)])


def test_numpy_attr_values_become_python_values():
    dataset = make_dataset(attrs={"n": np.int32(4), "x": np.float32(0.5), "s": np.str_("ok")})
    assert dataset.attrs == {"n": 4, "x": 0.5, "s": "ok"}
    assert [type(v) for v in dataset.attrs.values()] == [int, float, str]


def test_problem_and_trajectories_types_are_checked():
    problem = make_problem()
    trajectories = make_trajectories(problem)
    with pytest.raises(TypeError, match="problem must be an RMAB; got ndarray"):
        RMABDataset(problem.transitions, trajectories)
    with pytest.raises(TypeError, match="trajectories must be Trajectories; got tuple"):
        RMABDataset(problem, (trajectories.states, trajectories.actions))


def test_trajectories_must_fit_the_problem():
    problem = make_problem()
    with pytest.raises(ValueError, match="trajectories have N=4 arms"):
        RMABDataset(problem, make_trajectories(make_problem(n_arms=4)))
    with pytest.raises(ValueError, match="more than the budget K=1"):
        RMABDataset(make_problem(budget=1), make_trajectories(make_problem(budget=3)))
    with pytest.raises(ValueError, match=r"outside 0\.\.1"):
        RMABDataset(make_problem(n_states=2), make_trajectories(make_problem(n_states=3)))


def test_construction_copies_inputs_and_freezes_arrays():
    fields = full_fields()
    fields["arm_ids"] = np.array(fields["arm_ids"])
    fields["risk_groups"] = np.array(fields["risk_groups"])
    before = {name: np.array(value, copy=True) for name, value in fields.items() if name != "attrs"}
    attrs_before = dict(fields["attrs"])
    dataset = make_dataset(**fields)
    for name in before:
        value = getattr(dataset, name)
        assert not value.flags.writeable, name
        if isinstance(fields[name], np.ndarray):
            assert fields[name].flags.writeable, name
            assert not np.shares_memory(value, fields[name]), name
    fields["features"][...] = 99.0
    fields["true_rewards"][...] = 99.0
    fields["arm_ids"][0] = "changed"
    fields["attrs"]["added"] = 1
    fields["feature_names"].append("added")
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(dataset, name), value, err_msg=name)
    assert dataset.attrs == attrs_before
    with pytest.raises(ValueError, match="read-only"):
        dataset.features[0, 0] = 1.0
    with pytest.raises(AttributeError):
        dataset.features = None


def test_repr_is_short():
    text = repr(make_dataset(risk_groups=["a"] * N_ARMS, attrs={"seed": 1}))
    assert text == (
        "RMABDataset(RMAB(N=6, M=3, budget=2, discount=0.95), Trajectories(J=3, H=5, N=6), "
        "with=['risk_groups'], attrs=['seed'])"
    )


# --- writing: overwrite protection, atomicity -------------------------------------------------------


def test_existing_file_is_not_overwritten(tmp_path):
    path = tmp_path / "d.nc"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match=re.escape(f"{str(path)!r} already exists; pass overwrite=True")):
        save_dataset(make_dataset(), path)
    assert path.read_bytes() == b"precious"
    assert directory_listing(tmp_path) == ["d.nc"]


def test_overwrite_replaces_the_file(tmp_path):
    path = tmp_path / "d.nc"
    save_dataset(make_dataset(attrs={"version": 1}), path)
    save_dataset(make_dataset(attrs={"version": 2}), path, overwrite=True)
    assert load_dataset(path).attrs == {"version": 2}
    assert directory_listing(tmp_path) == ["d.nc"]


def test_path_may_be_a_string(tmp_path):
    path = str(tmp_path / "d.nc")
    save_dataset(make_dataset(), path)
    assert_same_dataset(load_dataset(path), load_dataset(tmp_path / "d.nc"))


def test_directory_and_missing_parent_are_refused(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a directory"):
        save_dataset(make_dataset(), tmp_path)
    missing = tmp_path / "no such folder" / "d.nc"
    with pytest.raises(FileNotFoundError, match=re.escape(f"directory {str(missing.parent)!r} does not exist")):
        save_dataset(make_dataset(), missing)
    assert directory_listing(tmp_path) == []


def test_save_needs_a_dataset(tmp_path):
    with pytest.raises(TypeError, match="dataset must be an RMABDataset; got Dataset"):
        save_dataset(make_dataset().to_xarray(), tmp_path / "d.nc")


def test_saved_file_gets_the_usual_permissions(tmp_path):
    """A temporary file made by tempfile.mkstemp would be 0600; the result should match a plain open()."""
    save_dataset(make_dataset(), tmp_path / "d.nc")
    (tmp_path / "plain").write_bytes(b"")
    assert stat.S_IMODE(os.stat(tmp_path / "d.nc").st_mode) == stat.S_IMODE(os.stat(tmp_path / "plain").st_mode)


def fail_partway(monkeypatch, exception=RuntimeError("disk full")):
    """Make the NetCDF write produce a partial file at its destination, then fail."""
    real_to_netcdf = xr.Dataset.to_netcdf
    destinations = []

    def to_netcdf(self, path, *args, **kwargs):
        destinations.append(path)
        real_to_netcdf(self, path, *args, **kwargs)
        with open(path, "r+b") as file:
            file.truncate(100)
        raise exception

    monkeypatch.setattr(xr.Dataset, "to_netcdf", to_netcdf)
    return destinations


@pytest.mark.parametrize("exception", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_failed_write_leaves_no_file(tmp_path, monkeypatch, exception):
    destinations = fail_partway(monkeypatch, exception)
    with pytest.raises(type(exception)):
        save_dataset(make_dataset(), tmp_path / "d.nc")
    assert len(destinations) == 1
    written = os.fspath(destinations[0])
    assert os.path.dirname(written) == str(tmp_path), "the temporary file must be beside the target"
    assert written != str(tmp_path / "d.nc"), "the write must not go to the target directly"
    assert directory_listing(tmp_path) == []


def test_failed_overwrite_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "d.nc"
    old = make_dataset(attrs={"version": 1})
    save_dataset(old, path)
    old_bytes = path.read_bytes()
    fail_partway(monkeypatch)
    with pytest.raises(RuntimeError, match="disk full"):
        save_dataset(make_dataset(attrs={"version": 2}), path, overwrite=True)
    assert path.read_bytes() == old_bytes
    assert directory_listing(tmp_path) == ["d.nc"]
    monkeypatch.undo()
    assert_same_dataset(load_dataset(path), old)


def test_failed_rename_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "d.nc"
    path.write_bytes(b"precious")

    def replace(source, destination):
        raise OSError("rename failed")

    monkeypatch.setattr(data_module.os, "replace", replace)
    with pytest.raises(OSError, match="rename failed"):
        save_dataset(make_dataset(), path, overwrite=True)
    assert path.read_bytes() == b"precious"
    assert directory_listing(tmp_path) == ["d.nc"]


def test_file_appearing_during_the_write_is_not_clobbered(tmp_path, monkeypatch):
    """Another process creates the target after the existence check: overwrite=False must still hold."""
    path = tmp_path / "d.nc"
    real_to_netcdf = xr.Dataset.to_netcdf

    def to_netcdf(self, destination, *args, **kwargs):
        real_to_netcdf(self, destination, *args, **kwargs)
        path.write_bytes(b"someone else's")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", to_netcdf)
    with pytest.raises(FileExistsError, match="already exists"):
        save_dataset(make_dataset(), path)
    assert path.read_bytes() == b"someone else's"
    assert directory_listing(tmp_path) == ["d.nc"]


def test_file_system_without_hard_links(tmp_path, monkeypatch):
    def link(source, destination):
        raise PermissionError("hard links not supported")

    monkeypatch.setattr(data_module.os, "link", link)
    dataset = make_dataset(**full_fields())
    path = save_dataset(dataset, tmp_path / "d.nc")
    assert directory_listing(tmp_path) == ["d.nc"]
    assert_same_dataset(load_dataset(path), dataset)
    with pytest.raises(FileExistsError, match="already exists"):
        save_dataset(dataset, path)
    assert directory_listing(tmp_path) == ["d.nc"]


def test_save_does_not_modify_the_dataset(tmp_path):
    dataset = make_dataset(**full_fields())
    copy = RMABDataset.from_xarray(dataset.to_xarray())
    save_dataset(dataset, tmp_path / "d.nc")
    assert_same_dataset(dataset, copy)


# --- reading bad files ------------------------------------------------------------------------------


def write_raw(ds: xr.Dataset, path) -> str:
    ds.to_netcdf(path, engine="h5netcdf")
    return str(path)


def test_missing_file(tmp_path):
    path = tmp_path / "nothing.nc"
    with pytest.raises(FileNotFoundError, match=re.escape(f"no dataset file at {str(path)!r}")):
        load_dataset(path)


def test_not_a_netcdf_file(tmp_path):
    path = tmp_path / "notes.nc"
    path.write_text("id,week,state\n1,1,0\n")
    with pytest.raises(ValueError, match=re.escape(f"could not read {str(path)!r} as a NetCDF-4 (HDF5) file")):
        load_dataset(path)


def test_truncated_file(tmp_path):
    path = save_dataset(make_dataset(), tmp_path / "d.nc")
    with open(path, "r+b") as file:
        file.truncate(200)
    with pytest.raises(ValueError, match="could not read"):
        load_dataset(path)


def test_missing_format_attribute(tmp_path):
    ds = make_dataset().to_xarray()
    del ds.attrs["format"]
    path = write_raw(ds, tmp_path / "d.nc")
    with pytest.raises(ValueError, match=re.escape("not a bayes-rmab dataset: attribute 'format' is missing")):
        load_dataset(path)


@pytest.mark.parametrize("version", ["bayes-rmab-dataset/2", "something else"])
def test_wrong_format_version(tmp_path, version):
    ds = make_dataset().to_xarray()
    ds.attrs["format"] = version
    path = write_raw(ds, tmp_path / "d.nc")
    with pytest.raises(
        ValueError,
        match=re.escape(f"dataset format {version!r} is not supported") + ".*bayes-rmab-dataset/1",
    ):
        load_dataset(path)


@pytest.mark.parametrize("name", ["transitions", "states", "actions"])
def test_missing_variable_is_named(tmp_path, name):
    path = write_raw(make_dataset().to_xarray().drop_vars(name), tmp_path / "d.nc")
    with pytest.raises(ValueError, match=re.escape(f"dataset variable {name!r}") + ".* is missing"):
        load_dataset(path)


@pytest.mark.parametrize("name", ["budget", "discount"])
def test_missing_attribute_is_named(tmp_path, name):
    ds = make_dataset().to_xarray()
    del ds.attrs[name]
    path = write_raw(ds, tmp_path / "d.nc")
    with pytest.raises(ValueError, match=re.escape(f"dataset attribute {name!r} is missing")):
        load_dataset(path)


def test_missing_allow_over_budget_means_false(tmp_path):
    ds = make_dataset().to_xarray()
    del ds.attrs["allow_over_budget"]
    assert not load_dataset(write_raw(ds, tmp_path / "d.nc")).trajectories.allow_over_budget


def test_bad_allow_over_budget(tmp_path):
    ds = make_dataset().to_xarray()
    ds.attrs["allow_over_budget"] = 2
    with pytest.raises(ValueError, match=re.escape("dataset attribute 'allow_over_budget' must be 0 or 1; got 2")):
        load_dataset(write_raw(ds, tmp_path / "d.nc"))


def test_variable_with_wrong_dims(tmp_path):
    ds = make_dataset().to_xarray()
    ds["states"] = ds["states"].rename(time="week")
    with pytest.raises(
        ValueError,
        match=re.escape(
            "dataset variable 'states' has dims ('trajectory', 'week', 'arm'); "
            "expected ('trajectory', 'time', 'arm')"
        ),
    ):
        load_dataset(write_raw(ds, tmp_path / "d.nc"))


def test_invalid_contents_are_caught_on_load(tmp_path):
    ds = make_dataset().to_xarray()
    ds["transitions"][1, 2, 0] = ds["transitions"][1, 2, 0] * 2
    with pytest.raises(ValueError, match=re.escape("transitions[1, 2, 0, :] sums to 2.000000, not 1")):
        load_dataset(write_raw(ds, tmp_path / "bad_rows.nc"))
    ds = make_dataset().to_xarray()
    ds["states"][0, 1, 2] = N_STATES
    with pytest.raises(ValueError, match=re.escape("states[0, 1, 2] = 3 is outside 0..2")):
        load_dataset(write_raw(ds, tmp_path / "bad_states.nc"))
    ds = make_dataset().to_xarray()
    ds.attrs["budget"] = 0
    with pytest.raises(ValueError, match="budget must be between 1 and the number of arms N=6; got 0"):
        load_dataset(write_raw(ds, tmp_path / "bad_budget.nc"))
    ds = make_dataset(risk_groups=["a"] * N_ARMS).to_xarray()
    ds["risk_group"] = ("arm", np.arange(N_ARMS))
    with pytest.raises(ValueError, match="risk_groups must be strings"):
        load_dataset(write_raw(ds, tmp_path / "bad_groups.nc"))


def test_next_state_names_must_match_state_names(tmp_path):
    ds = make_dataset(state_names=["a", "b", "c"]).to_xarray()
    ds = ds.assign_coords(next_state=["a", "b", "z"])
    with pytest.raises(
        ValueError,
        match="coordinate 'next_state' \\['a', 'b', 'z'\\] does not match coordinate 'state'",
    ):
        load_dataset(write_raw(ds, tmp_path / "d.nc"))


def test_unknown_variables_are_ignored_with_a_warning(tmp_path):
    dataset = make_dataset()
    ds = dataset.to_xarray()
    ds["observed_rewards"] = (("trajectory", "time", "arm"), np.zeros(ds["states"].shape))
    message = "ignoring variables that a bayes-rmab-dataset/1 dataset does not hold: ['observed_rewards']"
    with pytest.warns(UserWarning, match=re.escape(message)):
        loaded = load_dataset(write_raw(ds, tmp_path / "d.nc"))
    assert_same_dataset(loaded, dataset)


def test_from_xarray_needs_a_dataset():
    with pytest.raises(TypeError, match="expected an xarray.Dataset; got DataArray"):
        RMABDataset.from_xarray(make_dataset().to_xarray()["states"])
