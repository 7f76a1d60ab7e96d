"""The segmenters: mask shapes and ranges, colour accuracy on a synthetic view, U-Net training and
round trip, mask files and their errors, the mask cache, and Grounded-SAM on tiny random models."""

from dataclasses import replace

import numpy as np
import pytest
from fruitsplat.config import compose
from fruitsplat.errors import ConfigError, DatasetError
from fruitsplat.io import read_nerfstudio
from fruitsplat.io.images import write_mask
from fruitsplat.pipeline import mask_agreement
from fruitsplat.segment import (ColorSegmentConfig, FilesSegmentConfig, GroundedSamSegmentConfig, GtSegmentConfig,
                                UnetSegmentConfig, segment_capture)
from fruitsplat.segment.color import ColorSegmenter
from fruitsplat.segment.stage import cache_folder, compute_masks
from fruitsplat.segment.unet import UnetSegmenter
from fruitsplat.synth.dataset import generate

SMALL = ["scene.fruit.count=60", "scene.leaves.count=2500", "scene.tree.crown_radii=[0.8,0.8,0.6]",
         "scene.tree.crown_centre_height=1.4", "scene.tree.trunk_height=0.7", "cameras.n_views=6",
         "cameras.resolution=128", "render.sparse_points=0"]


def synthetic(root, preset="apple", seed=0):
    conf = compose("synth", [f"scene={preset}", f"scene.seed={seed}", "out=unused", *SMALL])
    generate(conf.scene, conf.cameras, conf.render, root, progress=False)
    cap = read_nerfstudio(root)
    cap.source.format = "synthetic"
    return cap


@pytest.fixture(scope="module")
def apple(tmp_path_factory):
    return synthetic(tmp_path_factory.mktemp("seg") / "apple")


def fruit(preset="apple"):
    return compose("config", [f"fruit={preset}"]).fruit


def test_color_segmenter_finds_the_apples_of_a_synthetic_view(apple):
    masks = compute_masks(ColorSegmenter(ColorSegmentConfig(), fruit().colour), apple, progress=False)
    assert masks.shape == apple.masks.shape and masks.dtype == np.float32
    assert set(np.unique(masks)) <= {0.0, 1.0}
    scores = mask_agreement(masks, apple.masks)
    assert scores["fruit_iou"] >= 0.7, scores


def test_color_range_wraps_through_red_and_rejects_bad_ranges():
    red = np.zeros((40, 40, 3), np.float32)
    red[10:30, 10:30] = [0.8, 0.05, 0.1]  # hue ~355°: inside [335, 25] only through the wrap
    mask = ColorSegmenter(ColorSegmentConfig(), fruit().colour).segment_one(red)
    assert mask[20, 20] == 1 and mask[0, 0] == 0
    with pytest.raises(ConfigError, match="fruit.colour.hue"):
        ColorSegmenter(ColorSegmentConfig(), replace(fruit().colour, hue=[[10.0]]))


def test_unet_training_lowers_its_loss_and_round_trips(apple, tmp_path):
    cfg = UnetSegmentConfig(base_channels=4, depth=2, tile=64, overlap=16)
    cfg.train = replace(cfg.train, steps=30, batch=2, crop=48, lr=1e-2)
    seg = UnetSegmenter(cfg)
    losses = seg.fit(apple.float_images(), apple.masks, progress=False)
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    prob = seg.segment_one(apple.image(0))  # 128² with 64² tiles: the tiled path
    assert prob.shape == apple.images.shape[1:3] and 0 <= prob.min() and prob.max() <= 1
    seg.save(tmp_path / "unet.pt")
    # the architecture comes from the file, the tiling from the config
    again = UnetSegmenter(replace(cfg, base_channels=16, depth=3)).load(tmp_path / "unet.pt")
    assert np.array_equal(again.segment_one(apple.image(0)), prob)


def test_unet_tiles_agree_with_one_pass_away_from_tile_borders(apple):
    cfg = UnetSegmentConfig(base_channels=4, depth=2, tile=256)
    seg = UnetSegmenter(cfg)
    whole = seg.predict(apple.image(0))
    seg.cfg = replace(cfg, tile=64, overlap=32)
    tiled = seg.predict(apple.image(0))
    assert whole.shape == tiled.shape == apple.images.shape[1:3]
    # a U-Net's receptive field is finite: tiles with context agree with the whole image well inside them
    assert np.abs(whole - tiled)[8:-8, 8:-8].mean() < 0.05


def test_files_reads_a_mask_folder_and_names_missing_masks(apple, tmp_path):
    folder = tmp_path / "masks"
    for name, m in zip(apple.names, apple.masks):
        write_mask(folder / (str(name).rsplit(".", 1)[0] + ".png"), 1 - m)
    got = segment_capture(apple, FilesSegmentConfig(path=str(folder)))
    assert np.allclose(got.masks, 1 - apple.masks, atol=1 / 255)
    (folder / (str(apple.names[2]).rsplit(".", 1)[0] + ".png")).unlink()
    with pytest.raises(DatasetError, match="1 of 6 images have no mask.*" + str(apple.names[2]).split("/")[-1].split(".")[0]):
        segment_capture(apple, FilesSegmentConfig(path=str(folder)))
    bare = replace(apple, masks=None)
    with pytest.raises(DatasetError, match="has no masks"):
        segment_capture(bare, FilesSegmentConfig())


def test_gt_needs_a_synthetic_scene(apple):
    assert segment_capture(apple, GtSegmentConfig()).masks is apple.masks
    real = replace(apple, source=replace(apple.source, format="nerfstudio"))
    with pytest.raises(ConfigError, match="segment=gt"):
        segment_capture(real, GtSegmentConfig())


def test_computed_masks_are_cached_next_to_the_dataset_in_the_fruitnerf_layout(apple):
    cfg = ColorSegmentConfig()
    first = segment_capture(apple, cfg, fruit())
    folder = cache_folder(apple, cfg, fruit())
    assert (folder / "segmenter.json").is_file()
    assert len(list(folder.rglob("*.png"))) == len(apple)
    # the cache is a plain mask folder: segment=files reads it back
    assert np.array_equal(segment_capture(apple, FilesSegmentConfig(path=str(folder))).masks, first.masks)
    # a second run reads the cache instead of segmenting again: an edit to a cached mask shows up
    edited = next(folder.rglob("*.png"))
    write_mask(edited, np.ones((apple.height, apple.width), np.float32))
    again = segment_capture(apple, cfg, fruit())
    assert sum(m.all() for m in again.masks) == 1 and not any(m.all() for m in first.masks)
    other = replace(cfg, open_fraction=0.01)
    assert cache_folder(apple, other, fruit()) != folder


def _tiny_grounded_sam(root):
    """Randomly initialised Grounding DINO and SAM, a few hundred kB, saved like downloaded checkpoints."""
    tf = pytest.importorskip("transformers")
    vocab = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "apple", "pear"]
    (root / "vocab.txt").write_text("\n".join(vocab) + "\n")
    swin = tf.SwinConfig(image_size=128, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                         window_size=2, out_indices=[2, 3, 4])
    bert = tf.BertConfig(vocab_size=len(vocab), hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=16, max_position_embeddings=32)
    dino_cfg = tf.GroundingDinoConfig(backbone_config=swin, text_config=bert, num_queries=10, encoder_layers=1,
                                      decoder_layers=2, d_model=32, encoder_ffn_dim=32, decoder_ffn_dim=32,
                                      encoder_attention_heads=2, decoder_attention_heads=2, max_text_len=16,
                                      encoder_n_points=1, decoder_n_points=1)
    tf.GroundingDinoForObjectDetection(dino_cfg).save_pretrained(root / "dino")
    tf.GroundingDinoProcessor(image_processor=tf.GroundingDinoImageProcessor(size={"shortest_edge": 128, "longest_edge": 128}),
                              tokenizer=tf.BertTokenizer(str(root / "vocab.txt"))).save_pretrained(root / "dino")
    vision = tf.SamVisionConfig(hidden_size=16, output_channels=8, num_hidden_layers=1, num_attention_heads=2,
                                image_size=64, patch_size=16, global_attn_indexes=[0], mlp_dim=16, window_size=2,
                                num_pos_feats=4)
    prompt = tf.SamPromptEncoderConfig(hidden_size=8, image_size=64, patch_size=16, mask_input_channels=4)
    decoder = tf.SamMaskDecoderConfig(hidden_size=8, num_hidden_layers=1, num_attention_heads=2, mlp_dim=16,
                                      iou_head_hidden_dim=8)
    tf.SamModel(tf.SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)
                ).save_pretrained(root / "sam")
    tf.SamProcessor(image_processor=tf.SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
                    ).save_pretrained(root / "sam")
    return root / "dino", root / "sam"


def test_grounded_sam_runs_end_to_end_on_tiny_random_models(apple, tmp_path):
    dino, sam = _tiny_grounded_sam(tmp_path)
    # random weights score boxes arbitrarily: threshold 0 keeps them all, so SAM really runs
    cfg = GroundedSamSegmentConfig(dino=str(dino), sam=str(sam), box_threshold=0.0, text_threshold=0.0,
                                   drop_large=False, cache=False)
    small = apple.subset([0, 1])
    got = segment_capture(small, cfg, fruit())
    assert got.masks.shape == small.masks.shape
    assert set(np.unique(got.masks)) <= {0.0, 1.0} and got.masks.any()
    # the paper's filter drops masks over max_area_fraction of the image: with 0 nothing is left
    none = segment_capture(small, replace(cfg, drop_large=True, max_area_fraction=0.0), fruit())
    assert not none.masks.any()


def test_grounded_sam_missing_checkpoint_says_where_to_put_it(apple, tmp_path):
    cfg = GroundedSamSegmentConfig(dino=str(tmp_path / "nowhere"), sam=str(tmp_path / "nowhere"), cache=False)
    with pytest.raises(ConfigError, match="segment.dino=.*nowhere.*no Grounding DINO checkpoint"):
        segment_capture(apple, cfg, fruit())


def test_unet_weights_are_cached_per_training_source(apple, tmp_path):
    from fruitsplat.segment import make_segmenter
    from fruitsplat.segment.stage import TrainingData

    loads = []

    def source(key):
        def load():
            loads.append(key)
            return apple.float_images()[:2], apple.masks[:2]
        return TrainingData(key, load)

    cfg = UnetSegmentConfig(base_channels=4, depth=2)
    cfg.train = replace(cfg.train, steps=2, batch=2, crop=32)
    first = make_segmenter(cfg, None, "cpu", source("apple"), tmp_path, progress=False)
    again = make_segmenter(cfg, None, "cpu", source("apple"), tmp_path, progress=False)
    assert loads == ["apple"]  # the second call loaded the cached weights instead of training
    assert np.array_equal(first.predict(apple.image(0)), again.predict(apple.image(0)))
    make_segmenter(cfg, None, "cpu", source("pear"), tmp_path, progress=False)
    assert loads == ["apple", "pear"] and len(list(tmp_path.glob("unet-*.pt"))) == 2
