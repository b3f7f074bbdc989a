"""The research-config reader bounds what it computes: hostile text is refused in one line."""
import subprocess
import sys
import textwrap
import time

import pytest

from admap.config import official
from admap.config.official import ConfigLimitError, UnsupportedConfigError, config_from_official, parse_config_text
from tests.config.official_configs import config_text

HOSTILE = [
    ("x = 10 ** 10 ** 8", r"config line 1: 10 \*\* 10 \*\* 8 would have about 332192809 bits; "
                          r"a config integer may have at most 4096"),
    ("x = 'a' * 10**11", r"config line 1: 'a' \* 10 \*\* 11 makes a value of 100000000001 items; "
                         r"a config value may hold at most 1048576"),
    ("a = [0] * 1000\nb = [a] * 1000\nc = [b] * 1000", r"config line 3: \[b\] \* 1000 makes a value of 1001001001"),
    ("a = 'a' * 1000000\nb = a + a", r"config line 2: a \+ a makes a value of 2000000 items"),
    ("a = [[1] * 1000] * 1000\nx = sum(a, [])", r"config line 2: the file asks for more than 10000000 items"),
    ("x = round(1, -10 ** 9)", r"config line 1: round\(1, -10 \*\* 9\): round\(\) to more than 1000 digits"),
    ("x = 3 ** 5000", r"config line 1: 3 \*\* 5000 would have about 7925 bits"),
    ("x = (2 ** 4000) * (2 ** 4000)", r"config line 1: 2 \*\* 4000 \* 2 \*\* 4000 has about 8002 bits"),
    ("a = [0] * 1000000\n" + "b = a == a\n" * 30, r"config line \d+: the file asks for more than 10000000 items"),
    ("a = [1] * 1000000\n" + "b = sum(a)\n" * 30, r"config line \d+: the file asks for more than 10000000 items"),
    ("a = [2 ** 4095] * 4\nb = sum(a)", r"config line 2: an integer of 4098 bits"),
    ("x = " + "[" * 150 + "]" * 150, r"config line 1: expressions nested deeper than 100 levels"),
    ("x = " + "-" * 100000 + "1", r"config text is nested too deeply to parse"),
]


@pytest.mark.parametrize(("text", "message"), HOSTILE, ids=[h[0][:24] for h in HOSTILE])
def test_hostile_values_are_refused_in_one_line(text, message):
    start = time.perf_counter()
    with pytest.raises(ConfigLimitError, match=message) as err:
        parse_config_text(text)
    assert "\n" not in str(err.value)
    assert time.perf_counter() - start < 10


def test_a_refusal_stops_the_file_even_when_the_model_does_not_use_the_value():
    text = config_text("nuscenes", "camera") + "\nunused = 10 ** 10 ** 8\n"
    with pytest.raises(ConfigLimitError, match=r"config line \d+: 10 \*\* 10 \*\* 8"):
        config_from_official(text)
    assert config_from_official(config_text("nuscenes", "camera")).num_vec == 50


def test_the_config_file_size_is_bounded(tmp_path):
    path = tmp_path / "big.py"
    path.write_text("x = 1\n" + "#" * official.MAX_TEXT_BYTES)
    with pytest.raises(ConfigLimitError, match=r"big\.py: config file is \d+ bytes; a config may be at most 1048576"):
        config_from_official(path)
    with pytest.raises(ConfigLimitError, match="config text is"):
        parse_config_text("x = 1\n" + "#" * official.MAX_TEXT_BYTES)


def test_values_within_the_limits_still_compute():
    env = parse_config_text("a = 2 ** 64\nb = [0] * 1000\nc = b + b\nd = 'ab' * 1000\ne = sum([[1], [2]], [])\n"
                            "f = round(2.5) + round(1234, -2)\ng = [b] * 100\nh = a * a\ni = '%d' % 3\n")
    assert env["a"] == 18446744073709551616
    assert len(env["c"]) == 2000
    assert len(env["d"]) == 2000
    assert env["e"] == [1, 2]
    assert env["f"] == 2 + 1200
    assert len(env["g"]) == 100
    assert env["h"] == 2 ** 128
    with pytest.raises(UnsupportedConfigError, match="string formatting with % is not allowed"):
        official._need(env, "i", "config")


@pytest.mark.parametrize("text", ["x = 10 ** 10 ** 8", "x = 'a' * 10**11"])
def test_the_reader_process_answers_instead_of_hanging(tmp_path, text):
    """As it happens: the reader run on a file in a fresh process, with a deadline."""
    path = tmp_path / "hostile.py"
    path.write_text(text + "\n")
    script = textwrap.dedent(f"""
        from admap.config.official import config_from_official, ConfigLimitError
        try:
            config_from_official({str(path)!r})
        except ConfigLimitError as e:
            print("refused:", e)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("refused: config line 1: ")
    assert proc.stdout.count("\n") == 1
