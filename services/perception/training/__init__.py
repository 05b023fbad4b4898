"""Train the embedded backend's crop encoder offline: render data, contrastive training,
held-out metrics. Not part of the service; run `python -m lensdff.perception.training`
(`train_vision_main`, the flags of `lensdff train-vision`), which reproduces the shipped
weights from a seed:

1. **Data** (`data`). Table scenes of 3 library objects (`make_scene`, scene seeds
   `TRAINING_SEED_MIN + 10_000 * seed + k`) seen from the protocol's wrist views
   (`test_views`), the demo views (`demo_views`) and random orbits around a target, rendered
   at the full 640x480. For every visible object the ground-truth mask's box is padded
   (random paddings around the segmenter's default, 10 % or at least 8 px) by the function
   inference pads with (`lensdff.perception.features.padded_box`) and cut exactly like
   `EmbeddedBackend.encode_crop` does (`square_crop_region` + `crop_to_input`), so the network
   trains on what inference feeds it: objects in clutter with neighbours partly inside the
   box. Per crop we keep the object's and each part's pooling weights on the feature grid
   (`mask_to_grid`).
2. **Captions** (`captions`). Object captions from category names (and the aliases no
   held-out paraphrase uses), colour words and many templates; part captions from the
   library's part names. All embedded once by the frozen all-MiniLM-L6-v2 (unit norm).
3. **Loss** (`train`; InfoNCE, temperature `TrainingConfig.temperature`): mask-pooled object
   features vs the whole object-caption bank (image -> text, every matching caption a
   positive); a caption vs the batch's objects (text -> image: what target selection does,
   and a batch holds whole views, so the competitors include the same view's neighbours);
   per-part mean pixel similarity: a part caption vs the object's parts (text -> region),
   and pooled part features vs the part-caption bank.
4. **Held-out metrics** (`train.evaluate_held_out`, by the one perception evaluation,
   `lensdff.perception.evaluation.evaluate_perception`) on scenes with seeds below
   `TRAINING_SEED_MIN`, rendered at 640x480 from the first wrist view of each target: target
   selection by mask-pooled crop features for category prompts and for
   `HELD_OUT_PARAPHRASES` (never in training), and the handle-vs-other-part check on
   held-out mugs and hammers.
"""

from lensdff.perception.training.train import train_vision, train_vision_main
from lensdff.perception.training.tunables import TRAINING, TRAINING_SEED_MIN, TrainingConfig

__all__ = ["TRAINING", "TRAINING_SEED_MIN", "TrainingConfig", "train_vision", "train_vision_main"]
