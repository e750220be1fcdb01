"""The transformers backend on a tiny random Qwen2.5-VL checkpoint built from a config (real load + generate)."""

from __future__ import annotations

import io
import shutil

import pytest
from PIL import Image

from fte_pipeline.vlm.base import VLMRequest, get_backend


def image_bytes(colour: tuple[int, int, int], size: tuple[int, int] = (64, 48), fmt: str = "JPEG") -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, format=fmt)
    return buf.getvalue()


def sample_requests() -> list[VLMRequest]:
    return [
        VLMRequest("Describe the road.", [image_bytes((200, 30, 30))], max_tokens=8, key="a"),
        VLMRequest(
            "Which lane is free?", [image_bytes((30, 200, 30), (100, 40), "PNG")], system="You are an expert driver.",
            few_shot=[("Example question", "Example answer")], max_tokens=8, key="b",
        ),
        VLMRequest("No picture here, only text.", [], max_tokens=8, key="c"),
    ]


def test_checkpoint_folder_is_a_real_qwen2_5_vl(tiny_checkpoint, tiny_backend):
    assert (tiny_checkpoint / "config.json").is_file() and (tiny_checkpoint / "preprocessor_config.json").is_file()
    assert type(tiny_backend.net).__name__ == "Qwen2_5_VLForConditionalGeneration"
    assert sum(p.numel() for p in tiny_backend.net.parameters()) < 200_000


def test_batched_generation_matches_one_by_one(tiny_backend):
    batch = tiny_backend.generate(sample_requests())
    assert [r.error for r in batch] == [None, None, None] and not any(r.cached for r in batch)
    assert all(r.model == tiny_backend.model for r in batch)
    single = [tiny_backend.generate([req])[0].text for req in sample_requests()]
    assert [r.text for r in batch] == single
    assert any(r.text for r in batch)


def test_image_placeholders_expand_to_merged_patch_counts(tiny_backend):
    big, small = image_bytes((1, 2, 3), (300, 200)), image_bytes((1, 2, 3), (28, 28))
    from fte_pipeline.vlm.images import decode_image

    text = tiny_backend.tokenizer.apply_chat_template(
        [{"role": "user", "content": [{"type": "image"}, {"type": "image"}, {"type": "text", "text": "x"}]}],
        tokenize=False, add_generation_prompt=True,
    )
    enc = tiny_backend._encode([text], [decode_image(big), decode_image(small)])
    grids = enc["image_grid_thw"]
    expected = int((grids.prod(-1) // 4).sum())
    assert int((enc["input_ids"] == tiny_backend.image_token_id).sum()) == expected
    assert int(enc["mm_token_type_ids"].sum()) == expected and enc["pixel_values"].shape[0] == int(grids.prod(-1).sum())


def test_seeded_sampling_is_reproducible_and_bad_images_fail_alone(tiny_backend):
    sampled = VLMRequest("Describe.", [image_bytes((9, 9, 9))], max_tokens=8, temperature=1.0, seed=7)
    assert tiny_backend.generate([sampled])[0].text == tiny_backend.generate([sampled])[0].text
    out = tiny_backend.generate([VLMRequest("x", [b"not an image"], key="bad"), sample_requests()[0]])
    assert out[0].error is not None and "bad" in out[0].error and "neither JPEG nor PNG" in out[0].error
    assert out[1].ok


def test_cache_answers_reruns_without_the_model(tiny_checkpoint, tmp_path):
    backend = get_backend("transformers", model=str(tiny_checkpoint), device="cpu", cache_dir=tmp_path / "cache")
    first = backend.generate(sample_requests())
    backend.net = None  # a rerun must not touch the model at all
    again = backend.generate(sample_requests())
    assert all(r.cached for r in again) and [r.text for r in again] == [r.text for r in first]


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.json"):
        get_backend("transformers", model=str(tmp_path))
    with pytest.raises(ValueError, match="unknown VLM backend"):
        get_backend("nope")


def test_processor_level_chat_template_is_used_when_the_tokenizer_has_none(tiny_checkpoint, tmp_path):
    import json

    folder = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint, folder)
    template = (folder / "chat_template.jinja").read_text()
    (folder / "chat_template.jinja").unlink()
    config = json.loads((folder / "tokenizer_config.json").read_text())
    config.pop("chat_template", None)
    (folder / "tokenizer_config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="no chat template"):
        get_backend("transformers", model=str(folder))
    (folder / "chat_template.json").write_text(json.dumps({"chat_template": template}))
    backend = get_backend("transformers", model=str(folder))
    assert backend.tokenizer.chat_template == template and backend.generate(sample_requests()[:1])[0].ok
