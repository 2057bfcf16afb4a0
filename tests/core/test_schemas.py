import collections
import json

import numpy as np
import pytest
import safetensors.numpy

from services.core.camera import Camera
from services.core.messages import (
    CODECS,
    DriveState,
    Frame,
    JobEvent,
    JobStatus,
    Latent,
    RemapCommand,
    SimCommand,
    Steering,
    decode,
)
from services.core.wire import DecodeError, read_safetensors_header, schema_of_encoding
from tests.helpers.fuzz import FUZZED_TOPICS, STRATEGIES, Fuzzer

# Frame's scalar metadata fields as the wire names them (the camera travels beside them)
SCALARS = (
    "sim",
    "seq",
    "sim_time_s",
    "steer_expert",
    "steer_applied",
    "speed_mps",
    "weather",
    "town",
    "pose_x_m",
    "pose_y_m",
    "pose_yaw_rad",
    "episode",
    "paint",
    "command",
)


def make_frame(h: int = 88, w: int = 200, seq: int = 7) -> Frame:
    rng = np.random.default_rng(seq)
    return Frame(
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        semantic=rng.integers(0, 13, (h, w), dtype=np.uint8),
        sim="sim0",
        seq=seq,
        sim_time_s=0.7,
        steer_expert=-0.25,
        steer_applied=0.125,
        speed_mps=5.5,
        weather=3,
        town="Town01",
        pose_x_m=12.5,
        pose_y_m=-3.0,
        pose_yaw_rad=1.5,
        camera=Camera(width=w, height=h),
        paint="carla08",
    )


def latent_with_map(vec: np.ndarray, semantic: np.ndarray | None = None) -> Latent:
    return Latent(
        latent=vec,
        sim="s",
        seq=2,
        sim_time_s=0.2,
        model="m1",
        remapping="paper",
        num_classes=7,
        semantic=np.full((88, 200), 6, np.uint8) if semantic is None else semantic,
        steer_expert=0.5,
    )


def frame_blob(rgb, semantic, **metadata) -> bytes:
    meta = {"schema": "slr.Frame/1", "sim": "s", "seq": "1", "sim_time_s": "0.0"}
    meta.update(metadata)
    return safetensors.numpy.save({"rgb": rgb, "semantic": semantic}, metadata=meta)


def assert_rejected(payload: bytes, kind: str, match: str | None = None, **kwargs) -> DecodeError:
    with pytest.raises(DecodeError, match=match) as err:
        decode(payload, **kwargs)
    assert err.value.kind == kind, err.value
    return err.value


@pytest.mark.parametrize("size", [(88, 200), (600, 800)])
def test_frame_round_trip(size):
    frame = make_frame(*size)
    back = decode(frame.encode(), CODECS[Frame.SCHEMA].encoding)
    assert isinstance(back, Frame)
    assert np.array_equal(back.rgb, frame.rgb) and np.array_equal(back.semantic, frame.semantic)
    assert not back.rgb.flags.writeable and not back.semantic.flags.writeable  # views of the bytes
    for name in SCALARS:
        assert getattr(back, name) == getattr(frame, name), name
    assert back.camera == frame.camera


def test_frame_is_plain_safetensors_with_schema_metadata():
    blob = make_frame().encode()
    header_len = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_len])
    assert header["__metadata__"]["schema"] == "slr.Frame/1"
    assert all(isinstance(v, str) for v in header["__metadata__"].values())
    arrays = safetensors.numpy.load(blob)
    assert arrays["rgb"].shape == (88, 200, 3) and arrays["semantic"].dtype == np.uint8


def test_frame_metadata_names_every_field_once_and_escapes_text():
    frame = make_frame()
    frame.town = 'Town "quoted" \\ \u00e9\n\t01'
    blob = frame.encode()
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")], object_pairs_hook=list)
    names = [name for name, _ in dict(header)["__metadata__"]]  # a key written twice counts twice
    assert sorted(names) == sorted(["schema", "camera", *SCALARS])
    metadata = dict(dict(header)["__metadata__"])
    assert metadata["town"] == frame.town
    assert Camera.from_json(metadata["camera"]) == frame.camera
    assert decode(frame.encode()).town == frame.town


def test_latent_round_trip_with_and_without_map():
    vec = np.linspace(-1, 1, 64, dtype=np.float32)
    plain = Latent(
        latent=vec, sim="s", seq=1, sim_time_s=0.1, model="m1", remapping="paper", num_classes=7
    )
    back = decode(plain.encode())
    assert np.array_equal(back.latent, vec) and back.semantic is None and back.num_classes == 7
    back = decode(latent_with_map(vec).encode())
    assert back.semantic.max() == 6 and back.remapping == "paper" and back.steer_expert == 0.5


@pytest.mark.parametrize(
    "message",
    [
        Steering(sim="sim0", seq=3, steer=-0.75, sim_time_s=0.3, model="ctl"),
        DriveState(
            sim="sim0",
            seq=3,
            sim_time_s=0.3,
            steer_applied=0.1,
            lateral_deviation_m=0.4,
            distance_m=10.0,
            lane_departures=1,
        ),
        JobEvent(
            job="j1", kind="label_removal", status=JobStatus.RUNNING, progress=0.5, result={"a": 1}
        ),
    ],
)
def test_json_round_trips_and_carry_schema(message):
    payload = message.encode()
    assert json.loads(payload)["schema"] == message.SCHEMA
    codec = CODECS[message.SCHEMA]
    assert codec.encoding == f"application/json;{message.SCHEMA}"
    assert schema_of_encoding(codec.encoding) == message.SCHEMA
    assert decode(payload, codec.encoding) == message
    assert decode(payload) == message  # sniffed from the payload alone


def test_json_ignores_fields_a_newer_sender_added():
    body = {"schema": "slr.Steering/1", "sim": "a", "seq": 1, "steer": 0.0, "brand_new": 3}
    assert decode(json.dumps(body).encode()).steer == 0.0


def test_rejects_another_schema():
    assert_rejected(make_frame().encode(), "schema", "slr.Latent/1", expected="slr.Latent/1")
    body = json.dumps({"schema": "slr.Steering/1", "sim": "a", "seq": 1, "steer": 0.0}).encode()
    assert_rejected(body, "schema", "expected 'slr.DriveState/1'", expected="slr.DriveState/1")
    assert_rejected(b'{"schema": "other.Thing/1"}', "schema")


def test_rejects_another_version():
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    assert_rejected(frame_blob(rgb, sem, schema="slr.Frame/2"), "version", "slr.Frame/2")
    with pytest.raises(DecodeError) as err:
        Frame.decode(frame_blob(rgb, sem, schema="slr.Frame/2"))
    assert err.value.kind == "version"
    body = b'{"schema": "slr.Steering/9", "sim": "a", "seq": 1, "steer": 0}'
    assert_rejected(body, "version")


def test_rejects_truncated_and_garbage_bytes():
    blob = make_frame().encode()
    assert_rejected(blob[:5], "truncated", expected=Frame.SCHEMA)
    assert_rejected(blob[:60], "truncated", expected=Frame.SCHEMA)
    assert_rejected(blob[:-1], "truncated", expected=Frame.SCHEMA)
    garbage = np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    assert_rejected(garbage, "garbage", expected=Frame.SCHEMA)
    assert_rejected(
        b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!", "garbage", expected=Frame.SCHEMA
    )
    assert_rejected(b'{"schema": "slr.Steering/1", "sim"', "truncated", expected=Steering.SCHEMA)
    assert_rejected(b"\xff\xfe", "garbage", expected=Steering.SCHEMA)


def test_rejects_wrong_dtype_and_shape():
    sem = np.zeros((4, 4), np.uint8)
    assert_rejected(frame_blob(np.zeros((4, 4, 3), np.float32), sem), "dtype", "float32")
    assert_rejected(frame_blob(np.zeros((4, 4), np.uint8), sem), "shape", "rgb")
    assert_rejected(frame_blob(np.zeros((4, 4, 4), np.uint8), sem), "shape", "rgb")
    assert_rejected(frame_blob(np.zeros((4, 4, 3), np.uint8), sem.astype(np.int64)), "dtype")
    no_map = safetensors.numpy.save(
        {"rgb": np.zeros((4, 4, 3), np.uint8)},
        metadata={"schema": "slr.Frame/1", "sim": "s", "seq": "1", "sim_time_s": "0"},
    )
    assert_rejected(no_map, "shape", "semantic")
    bad_latent = safetensors.numpy.save(
        {"latent": np.zeros((2, 3), np.float32)},
        metadata={"schema": "slr.Latent/1", "sim": "s", "seq": "1", "sim_time_s": "0"},
    )
    assert_rejected(bad_latent, "shape", "latent")


def test_rejects_rgb_and_semantic_of_different_sizes():
    err = assert_rejected(
        frame_blob(np.zeros((88, 200, 3), np.uint8), np.zeros((600, 800), np.uint8)),
        "size_mismatch",
    )
    assert "(88, 200)" in str(err) and "(600, 800)" in str(err)


def test_rejects_label_ids_above_12():
    sem = np.zeros((4, 4), np.uint8)
    sem[2, 3] = 13
    assert_rejected(frame_blob(np.zeros((4, 4, 3), np.uint8), sem), "label_range", "13")
    latent = latent_with_map(np.zeros(4, np.float32), np.full((2, 2), 7, np.uint8))
    assert_rejected(latent.encode(), "label_range", "0..6")


@pytest.mark.parametrize("steer", ["nan", "inf", "1.5", "-1.01"])
def test_rejects_nan_or_out_of_range_steering(steer):
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    assert_rejected(frame_blob(rgb, sem, steer_expert=steer), "steer_range", "steer_expert")
    value = {"nan": "NaN", "inf": "Infinity"}.get(steer, steer)
    body = f'{{"schema":"slr.Steering/1","sim":"a","seq":1,"steer":{value}}}'.encode()
    assert_rejected(body, "steer_range", "steer")


def test_rejects_nan_latent_and_bad_fields():
    nan = Latent(
        latent=np.array([0.0, np.nan], np.float32),
        sim="s",
        seq=1,
        sim_time_s=0,
        model="m",
        remapping="identity",
    )
    assert_rejected(nan.encode(), "nan")
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    assert_rejected(frame_blob(rgb, sem, seq="seven"), "field", "seq")
    assert_rejected(b'{"schema":"slr.Steering/1","sim":"a","seq":-1,"steer":0}', "range", "seq")


def test_encoding_refuses_to_write_nan_json():
    with pytest.raises(ValueError, match="finite number"):
        Steering(sim="a", seq=1, steer=float("nan"))


def test_blobs_interoperate_with_the_safetensors_library():
    frame = make_frame()
    theirs = safetensors.numpy.load(frame.encode())  # ours -> safetensors
    assert np.array_equal(theirs["rgb"], frame.rgb)
    assert np.array_equal(theirs["semantic"], frame.semantic)
    blob = frame_blob(frame.rgb, frame.semantic, steer_expert="0.5")  # safetensors -> ours
    back = decode(blob)
    assert np.array_equal(back.rgb, frame.rgb) and back.steer_expert == 0.5
    vec = np.arange(5, dtype=np.float32)
    latent = Latent(latent=vec, sim="s", seq=0, sim_time_s=0, model="m", remapping="identity")
    assert np.array_equal(safetensors.numpy.load(latent.encode())["latent"], vec)


def test_rejects_unsupported_dtypes_and_inconsistent_shapes():
    blob = bytearray(frame_blob(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint8)))
    header_len = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_len])
    header["rgb"]["shape"] = [4, 4, 4]
    text = json.dumps(header, separators=(",", ":")).encode()
    forged = len(text).to_bytes(8, "little") + text + bytes(blob[8 + header_len :])
    assert_rejected(forged, "garbage", "does not fit")


def test_rejects_negative_dimensions_whose_product_fits():
    blob = bytearray(frame_blob(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint8)))
    header_len = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_len])
    header["semantic"]["shape"] = [-4, -4]  # (-4) * (-4) = 16 bytes: the size still matches
    text = json.dumps(header, separators=(",", ":")).encode()
    forged = len(text).to_bytes(8, "little") + text + bytes(blob[8 + header_len :])
    assert_rejected(forged, "garbage", "does not fit")


def forge(blob: bytes, header: bytes) -> bytes:
    """`blob` with another header before the same data bytes."""
    header_len = int.from_bytes(blob[:8], "little")
    return len(header).to_bytes(8, "little") + header + blob[8 + header_len :]


def test_forged_headers_around_a_valid_table_are_rejected():
    blob = make_frame().encode()
    header = blob[8 : 8 + int.from_bytes(blob[:8], "little")].rstrip(b" ")
    table = header[header.index(b',"rgb"') :]
    metadata = header[len(b'{"__metadata__":') : -len(table)]
    cases = {
        # a second object before the table: not one metadata object
        "garbage": forge(blob, b'{"__metadata__":' + metadata + b',"x":{}' + table),
        # bytes after the closing brace that are not padding
        "garbage ": forge(blob, header + b"x   "),
        # the data one byte short of the table
        "truncated": forge(blob, header)[:-1],
        # metadata that is not an object
        "garbage  ": forge(blob, b'{"__metadata__":[1,2]' + table),
    }
    for kind, payload in cases.items():
        assert_rejected(payload, kind.strip(), expected=Frame.SCHEMA)


def test_numpy_scalars_encode_like_python_numbers():
    frame = make_frame()
    frame.seq, frame.weather, frame.episode = np.int64(9), np.int32(2), np.uint8(4)
    frame.sim_time_s, frame.speed_mps, frame.steer_expert = (
        np.float64(0.1),
        np.float32(2.5),
        np.float64(-0.25),
    )
    back = decode(frame.encode())
    assert (back.seq, back.weather, back.episode) == (9, 2, 4)
    assert (back.sim_time_s, back.speed_mps, back.steer_expert) == (0.1, 2.5, -0.25)
    assert all(type(getattr(back, k)) in (int, float, str) for k in SCALARS)


def test_a_camera_that_is_not_text_is_a_field_error():
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    assert_rejected(frame_blob(rgb, sem, camera="{not json"), "field", "camera")
    blob = make_frame(2, 2).encode()
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    header["__metadata__"]["camera"] = {"width": 2}
    assert_rejected(forge(blob, json.dumps(header).encode()), "field", "camera")


def test_a_camera_cut_from_a_sensor_round_trips_and_a_crop_outside_it_is_a_field_error():
    frame = make_frame()
    frame.camera = Camera.corl2017()
    assert decode(frame.encode()).camera == Camera.corl2017()
    blob = frame.encode()
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    camera = json.loads(header["__metadata__"]["camera"]) | {"crop_bottom": 700}
    header["__metadata__"]["camera"] = json.dumps(camera)
    assert_rejected(forge(blob, json.dumps(header).encode()), "field", "crop rows 115..700")


def test_a_frame_from_before_paint_profiles_reads_an_empty_paint():
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    assert decode(frame_blob(rgb, sem)).paint == ""


def test_large_payloads_are_written_into_the_reused_buffer():
    buffer = bytearray()
    for h, w in [(600, 800), (480, 640), (600, 800)]:
        frame = make_frame(h, w)
        assert frame.encode(buffer) is buffer and buffer == frame.encode()
        assert np.array_equal(decode(bytes(buffer)).rgb, frame.rgb)
    small = make_frame()
    assert small.encode(buffer) == small.encode() and buffer != small.encode()


def test_metadata_nested_past_the_json_limit_is_rejected_as_the_header_reader_does():
    blob = make_frame(4, 4).encode()
    header = blob[8 : 8 + int.from_bytes(blob[:8], "little")].rstrip(b" ")
    table = header[header.index(b',"rgb"') :]
    metadata = header[len(b'{"__metadata__":') : -len(table)]
    for depth in (1021, 1022, 1023, 1024):  # orjson's nesting limit lies among these
        nested = metadata[:-1] + b',"deep":' + b"[" * depth + b"]" * depth + b"}"
        payload = forge(blob, b'{"__metadata__":' + nested + table)
        try:
            read_safetensors_header(payload)
        except DecodeError as err:
            assert_rejected(payload, err.kind, expected=Frame.SCHEMA)
        else:
            assert decode(payload, expected=Frame.SCHEMA).seq == 7


def test_memoryview_payloads_decode():
    frame = make_frame()
    back = decode(memoryview(frame.encode()), expected=Frame.SCHEMA)
    assert np.array_equal(back.rgb, frame.rgb) and back.seq == frame.seq


def test_a_frame_of_other_tensors_is_a_shape_error():
    blob = safetensors.numpy.save(
        {"x" * 5000: np.zeros(1, np.uint8)}, metadata={"schema": "slr.Frame/1"}
    )
    assert_rejected(blob, "shape", expected=Frame.SCHEMA)


ODD_VALUES = [None, 5, 2.5, True, [1], {"a": 1}, "", "x", "nan", "3.0", "1e400", " 4 "]


@pytest.mark.parametrize("name", [*SCALARS, "camera"])
def test_every_odd_metadata_value_reads_or_is_an_error_naming_its_field(name):
    frame = make_frame(2, 2)
    blob = frame.encode()
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    for value in [*ODD_VALUES, "absent"]:
        metadata = dict(header["__metadata__"])
        if value == "absent":
            del metadata[name]
        else:
            metadata[name] = value
        forged = forge(blob, json.dumps({**header, "__metadata__": metadata}).encode())
        try:
            back = decode(forged, expected=Frame.SCHEMA)
        except DecodeError as err:
            assert err.kind in ("field", "steer_range", "nan", "range"), (value, err)
            assert name in str(err), (value, err)
        else:
            assert all(type(getattr(back, k)) in (int, float, str) for k in SCALARS), value


# ---------------------------------------------------------------- out-of-range values


def frame_with(**metadata: str) -> bytes:
    return forge_metadata(make_frame(4, 4).encode(), metadata)


def forge_metadata(blob: bytes, changes: dict) -> bytes:
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    header["__metadata__"] = header["__metadata__"] | changes
    return forge(blob, json.dumps(header).encode())


@pytest.mark.parametrize(
    ("field", "value", "kind"),
    [
        ("sim_time_s", "nan", "nan"),
        ("sim_time_s", "inf", "nan"),
        ("speed_mps", "-inf", "nan"),
        ("speed_mps", "-0.5", "range"),
        ("pose_x_m", "1e400", "nan"),
        ("pose_yaw_rad", "nan", "nan"),
        ("seq", "-1", "range"),
        ("episode", "-3", "range"),
        ("steer_applied", "inf", "steer_range"),
        ("sim", "", "field"),
        ("sim", "a/b", "field"),
        ("sim", "*", "field"),
    ],
)
def test_a_frame_with_an_out_of_range_value_is_malformed_of_a_clear_kind(field, value, kind):
    err = assert_rejected(frame_with(**{field: value}), kind, expected=Frame.SCHEMA)
    assert field in str(err)


def test_a_frame_or_latent_without_pixels_or_values_is_a_shape_error():
    empty = frame_blob(np.zeros((0, 4, 3), np.uint8), np.zeros((0, 4), np.uint8))
    assert_rejected(empty, "shape", "pixels")
    blob = safetensors.numpy.save(
        {"latent": np.zeros(0, np.float32)},
        metadata={"schema": "slr.Latent/1", "sim": "s", "seq": "1", "sim_time_s": "0"},
    )
    assert_rejected(blob, "shape", "empty")


@pytest.mark.parametrize(
    ("field", "value", "kind"),
    [
        ("seq", "-2", "range"),
        ("sim", "x y", "field"),
        ("sim_time_s", "-inf", "nan"),
        ("num_classes", "0", "range"),
        ("num_classes", "14", "range"),
        ("steer_expert", "nan", "steer_range"),
    ],
)
def test_a_latent_with_an_out_of_range_value_is_malformed(field, value, kind):
    blob = latent_with_map(np.zeros(4, np.float32), np.zeros((2, 2), np.uint8)).encode()
    assert_rejected(forge_metadata(blob, {field: value}), kind, field, expected=Latent.SCHEMA)


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("schema", "field", "value", "kind"),
    [
        ("slr.Steering/1", "sim_time_s", NAN, "nan"),
        ("slr.Steering/1", "sim", "a/b", "field"),
        ("slr.Steering/1", "sim", "", "field"),
        ("slr.Steering/1", "steer", -INF, "steer_range"),
        ("slr.DriveState/1", "x_m", NAN, "nan"),
        ("slr.DriveState/1", "lateral_deviation_m", INF, "nan"),
        ("slr.DriveState/1", "speed_mps", -1, "range"),
        ("slr.DriveState/1", "distance_m", -0.1, "range"),
        ("slr.DriveState/1", "lane_departures", -1, "range"),
        ("slr.DriveState/1", "expert_takeovers", -4, "range"),
        ("slr.DriveState/1", "steer_applied", 1.5, "steer_range"),
        ("slr.DriveState/1", "steer_applied", NAN, "steer_range"),
        ("slr.DriveState/1", "seq", -1, "range"),
        ("slr.DriveState/1", "sim", "*", "field"),
    ],
)
def test_json_messages_with_out_of_range_values_are_malformed(schema, field, value, kind):
    body = {"schema": schema, "sim": "sim0", "seq": 1, "sim_time_s": 0.5, "steer": 0.0}
    payload = json.dumps(body | {"steer_applied": 0.0, field: value}).encode()  # NaN: bare
    assert_rejected(payload, kind, field, expected=schema)


def test_valid_messages_at_the_edges_of_their_ranges_decode():
    state = DriveState(sim="sim-0.a_b", seq=0, sim_time_s=0.0, steer_applied=-1.0, speed_mps=0.0)
    assert decode(state.encode()) == state
    frame = make_frame(2, 2, seq=0)
    frame.steer_expert, frame.speed_mps = 1.0, 0.0
    assert decode(frame.encode()).seq == 0


def test_an_encoding_that_names_another_schema_is_refused_even_over_a_valid_payload():
    steering = Steering(sim="sim0", seq=1, steer=0.0).encode()
    err = assert_rejected(
        steering, "schema", encoding="application/json;slr.Latent/1", expected=Steering.SCHEMA
    )
    assert "encoding names 'slr.Latent/1'" in str(err)
    assert_rejected(
        steering, "version", encoding="application/json;slr.Steering/2", expected=Steering.SCHEMA
    )
    # an encoding with no schema id (a plain tool's) or another parameter leaves the key's
    for encoding in ("application/json", "text/plain;charset=utf-8", "zenoh/bytes"):
        assert decode(steering, encoding, Steering.SCHEMA).seq == 1


@pytest.mark.parametrize("opening", [b"[", b'{"a":'])
def test_json_nested_past_the_recursion_limit_is_garbage(opening):
    assert_rejected(opening * 100_000, "garbage", expected=Steering.SCHEMA)
    assert_rejected(opening * 100_000, "garbage")  # sniffing the schema, too
    rgb, sem = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint8)
    camera = (opening * 100_000).decode()
    assert_rejected(frame_blob(rgb, sem, camera=camera), "field", "camera")


@pytest.mark.parametrize("entry", ["data_offsets", "shape", "dtype"])
def test_a_tensor_table_entry_of_another_type_is_malformed(entry):
    blob = make_frame(4, 4).encode()
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    for value in [["a", "b"], [0, None], [0, [1]], [True, 48], [4, 4, 3.5], None, 5, [1], {}]:
        forged = json.loads(json.dumps(header))
        forged["rgb"][entry] = value
        with pytest.raises(DecodeError) as err:
            decode(forge(blob, json.dumps(forged).encode()), expected=Frame.SCHEMA)
        assert err.value.kind in ("garbage", "truncated", "dtype"), (value, err.value)


def test_thousands_of_fuzzed_samples_are_all_decode_errors():
    # every strategy of the bus fuzz's generator, on every live key: the generator decodes each
    # candidate and raises when garbage, a cut payload, an out-of-range value or a malformed
    # request decodes, or when decoding raises something other than DecodeError
    fuzzer = Fuzzer(seed=7)
    made = collections.Counter(
        (sample.topic.name, sample.strategy) for sample in fuzzer.samples(3000)
    )
    assert {strategy for _, strategy in made} == set(STRATEGIES)
    assert {topic for topic, _ in made} == {t.name for t in FUZZED_TOPICS}
    for schema in (SimCommand.SCHEMA, RemapCommand.SCHEMA):
        for _ in range(200):
            fuzzer.request(schema)


def test_the_command_is_checked_and_reads_as_lane_following_when_absent():
    from services.core.camera import LANE_FOLLOW, TURN_RIGHT

    frame = make_frame()
    frame.command = TURN_RIGHT
    assert decode(frame.encode()).command == TURN_RIGHT
    frame.command = 7
    with pytest.raises(DecodeError, match="command=7"):
        decode(frame.encode())
    blob = make_frame().encode()
    header_len = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_len])
    del header["__metadata__"]["command"]  # a frame from before the field
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (header_len - len(text))
    assert decode(blob[:8] + text + blob[8 + header_len :]).command == LANE_FOLLOW
