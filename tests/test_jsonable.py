"""core.formats.jsonable: one JSON-safe copy for the store's JSON columns and evaluation files."""

import json

import numpy as np

from core.formats.jsonable import jsonable


def test_numpy_values_become_json_and_non_finite_numbers_none():
    value = {1: np.float32(2.5), "a": (np.int64(3), np.bool_(True), np.array([[np.nan, 1.0]])),
             "b": [float("inf"), -np.inf, np.float64(0.25)], "c": "text", "d": None}
    out = jsonable(value)
    assert out == {"1": 2.5, "a": [3, True, [[None, 1.0]]], "b": [None, None, 0.25], "c": "text", "d": None}
    assert type(out["a"][0]) is int and type(out["a"][1]) is bool and type(out["1"]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out  # strict JSON: no NaN or Infinity


def test_evaluation_and_the_store_share_it():
    import core.evaluate
    import db.store.values

    assert core.evaluate._jsonable is jsonable and db.store.values.jsonable is jsonable
