"""One held-out fold: the split of the cross-validation and a model fitted on its training part."""

import pytest
import torch

from dlsr_torch.data import image_wise_folds, object_wise_folds
from dlsr_torch.errors import ConfigError
from dlsr_torch.evaluation.holdout import fit_on_holdout, holdout_split

from tests.detection.conftest import TINY, tiny_dataset  # noqa: F401 (fixture)


def test_holdout_split_is_the_cv_fold(tiny_dataset):
    for fold in range(4):
        train, test = holdout_split(tiny_dataset, n_folds=4, fold=fold, seed=3)
        want_train, want_test = image_wise_folds(len(tiny_dataset), 4, seed=3)[fold]
        assert train == want_train.tolist() and test == want_test.tolist()
        assert sorted(train + test) == list(range(len(tiny_dataset)))
    train, test = holdout_split(tiny_dataset, split="object", n_folds=2, fold=1)
    want = object_wise_folds(tiny_dataset.object_ids, 2, seed=0)[1]
    assert (train, test) == (want[0].tolist(), want[1].tolist())
    assert not {tiny_dataset.object_ids[i] for i in train} & {tiny_dataset.object_ids[i] for i in test}
    with pytest.raises(ConfigError, match=r"fold must be an integer in \[0, 5\)"):
        holdout_split(tiny_dataset, fold=5)


def test_fit_on_holdout_scores_unseen_images(tiny_dataset):
    h = fit_on_holdout(tiny_dataset, TINY.replace(random_negatives=2), n_folds=4, fold=0, max_train_images=4)
    assert len(h.train) == 4 and not set(h.train) & set(h.test) and h.model.is_fitted
    n_labelled = sum(tiny_dataset[i].positives.shape[0] + tiny_dataset[i].negatives.shape[0] for i in h.train)
    assert n_labelled < h.n_rectangles <= n_labelled + 2 * 4  # the random negatives were added
    assert 0.0 <= h.test_accuracy <= 1.0 and h.train_accuracy >= 0.5
    # the test accuracy is the model's on the held-out labelled rectangles
    from dlsr_torch.pipeline import labelled_crops

    assert h.scored == h.test
    c, m, y, _ = labelled_crops(tiny_dataset[i] for i in h.test)
    assert h.test_accuracy == pytest.approx(float((h.model.predict(c, m) == y).double().mean()))
    one = fit_on_holdout(tiny_dataset, TINY, n_folds=4, fold=0, max_train_images=2, max_test_images=1)
    assert one.scored == one.test[:1] and len(one.test) == 2
    c, m, y, _ = labelled_crops([tiny_dataset[one.test[0]]])
    assert one.test_accuracy == pytest.approx(float((one.model.predict(c, m) == y).double().mean()))


def test_fit_on_holdout_trains_on_symmetry_copies(tiny_dataset, monkeypatch):
    from dlsr_torch.pipeline import GraspRecognizer

    seen = []
    fit = GraspRecognizer.fit
    monkeypatch.setattr(GraspRecognizer, "fit", lambda self, c, m, y: (seen.append(int(y.numel())), fit(self, c, m, y))[1])
    h = fit_on_holdout(tiny_dataset, TINY.replace(augment=["turn", "mirror"]), n_folds=4, fold=0, max_train_images=3)
    n_labelled = sum(tiny_dataset[i].positives.shape[0] + tiny_dataset[i].negatives.shape[0] for i in h.train)
    assert h.n_rectangles == n_labelled and seen == [4 * n_labelled]


@pytest.mark.parametrize("name,value", [("max_train_images", -1), ("max_train_images", 0), ("max_test_images", -1), ("max_test_images", 1.5),
                                        ("max_test_images", True)])
def test_fit_on_holdout_refuses_limits_below_one(tiny_dataset, name, value):
    # -1 used to slice from the end (7 of 8 training images) and 0 to fail deep inside
    with pytest.raises(ConfigError, match=f"{name} must be an integer >= 1 or None"):
        fit_on_holdout(tiny_dataset, TINY, n_folds=4, **{name: value})
