"""The command line's KEY=VALUE / JSON option parser (hjgym.cli._options), alone and inside both CLIs."""

import argparse
import re

import pytest

from hjgym.cli._options import MergeOptions, option_type, parse_option, parse_value


def test_values_are_json_where_they_are_json():
    assert parse_value("2") == 2 and parse_value("1e-3") == 1e-3
    assert parse_value("true") is True and parse_value("null") is None
    assert parse_value("[41, 101, 61]") == [41, 101, 61]
    assert parse_value("fast") == "fast" and parse_value("") == ""


def test_key_value_and_json_object_give_the_same_dict():
    assert parse_option("gamma=2") == {"gamma": 2} == parse_option('{"gamma": 2}')
    assert parse_option(" mode = a=b") == {"mode": " a=b"}  # the first '=' splits; the key is stripped
    assert parse_option('{"a": 1, "b": [1, 2]}') == {"a": 1, "b": [1, 2]}


@pytest.mark.parametrize("bad", ["gamma", "=2", "  =x", '{"a": 1', "{a: 1}"])
def test_bad_options_name_the_bad_value(bad):
    with pytest.raises(ValueError, match=re.escape(repr(bad))):
        parse_option(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        option_type(bad)


def test_repeated_options_merge_and_the_default_is_not_shared():
    parser = argparse.ArgumentParser()
    parser.add_argument("--opt", action=MergeOptions)
    args = parser.parse_args(["--opt", "a=1", "--opt", '{"b": 2, "a": 3}', "--opt", "c=x"])
    assert args.opt == {"a": 3, "b": 2, "c": "x"}
    assert parser.parse_args([]).opt == {}  # a fresh parse starts empty: nothing leaked into the default
    with pytest.raises(SystemExit):
        parser.parse_args(["--opt", "novalue"])


def test_both_commands_use_the_shared_parser(capsys):
    from hjgym.cli import build_parser

    parser = build_parser()
    ev = parser.parse_args(["evaluate", "dubins", "--param", "epsilon=0.1", "--env-arg", "terminate_on_collision=false",
                            "--env-arg", '{"value_grid": [21, 51, 31]}', "--nominal-arg", "rate=-0.1"])
    assert ev.param == {"epsilon": 0.1}
    assert ev.env_arg == {"terminate_on_collision": False, "value_grid": [21, 51, 31]}
    assert ev.nominal_arg == {"rate": -0.1}
    tr = parser.parse_args(["train", "dubins", "--env-kwargs", '{"disturbance": "none"}', "--env-kwargs", "seed=1",
                            "--algo-kwargs", "n_steps=64"])
    assert tr.env_kwargs == {"disturbance": "none", "seed": 1} and tr.algo_kwargs == {"n_steps": 64}
    for argv in (["evaluate", "dubins", "--env-arg", "oops"], ["train", "dubins", "--algo-kwargs", "oops"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert "'oops'" in capsys.readouterr().err  # the error names the bad value
