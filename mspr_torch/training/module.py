"""The one LightningModule: trains every head of a :class:`HeadBank` with LMNN.

All heads (scales x offsets) are trained together: one step embeds the training
frames with every head at once, (H, N, E), and evaluates the LMNN loss of a
mini-batch of anchor frames against all training frames, batched over heads
(Chen et al. 2016, §3.3; Weinberger et al. 2005).

Held-out frames: every ``val_every``-th reference frame (indices
``val_every - 1, 2 * val_every - 1, ...``; 20 % for ``val_every = 5``) is kept out
of training entirely (neither anchor, target nor impostor) but keeps its
place-field labels. Every frame of a field of ``val_every`` frames or more thus
has training frames around it, and the split is the same for every head and
every run. The validation criterion is place recognition at the frame level: the
k-NN accuracy of held-out frames, i.e. whether their nearest training frames under
the current metric belong to the same place field, averaged over heads
(``val/knn_acc``), plus one value per head (``val/knn_acc/<key>``).

Impostor candidates: with ``loss.max_candidates`` set, the impostors of every
(head, training frame) are searched densely on the current metric at the start
and then as the :class:`~mspr_torch.training.refresh.RefreshSchedule` says
(:meth:`LMNNLoss.find_candidates`), and steps evaluate hinges only on them (see
:mod:`mspr_torch.heads.neighbours`). Each search logs ``train/candidates`` (K),
``train/impostors_missed`` (active hinge terms the new set lacks, 0 unless the cap
was hit), ``train/impostors_missed_previous`` (terms the set used until then
lacked), as fractions of the active terms, and ``train/refresh_every`` (the
interval until the next search). The metric of the latest search and the interval
are checkpointed, so a resumed run rebuilds the same set.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any, Sequence

import lightning as L
import torch

from mspr_torch import matmul
from mspr_torch.heads.bank import HeadBank
from mspr_torch.heads.lmnn import LMNNLoss
from mspr_torch.heads.mahalanobis import shrink_toward_euclidean
from mspr_torch.heads.neighbours import ImpostorCandidates, select_target_neighbours
from mspr_torch.scales import Tiling
from mspr_torch.training.refresh import RefreshSchedule
from mspr_torch.training.settings import DEFAULT_OPTIMIZER, SHRINKAGE_RULES, OptimizerFactory

log = logging.getLogger(__name__)

#: Version of the ``mspr_heads`` block written into checkpoints.
CHECKPOINT_FORMAT = 1


def split_reference(n_frames: int, val_every: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """Deterministic held-out split: every ``val_every``-th frame is held out.

    Args:
        n_frames: R.
        val_every: hold out frames ``val_every - 1, 2 * val_every - 1, ...`` (>= 2).

    Returns:
        (train_idx, val_idx): long index tensors, increasing.
    """
    if val_every < 2:
        raise ValueError(f"val_every must be >= 2 (hold out 1 frame in val_every), got {val_every}")
    idx = torch.arange(n_frames)
    is_val = (idx % val_every) == (val_every - 1)
    if not is_val.any():
        raise ValueError(f"no held-out frame: {n_frames} frames with val_every={val_every}")
    return idx[~is_val], idx[is_val]


@torch.no_grad()
def knn_accuracy(
    query_emb: torch.Tensor,
    ref_emb: torch.Tensor,
    query_labels: torch.Tensor,
    ref_labels: torch.Tensor,
    k: int = 1,
    max_chunk_elements: int = 2**24,
) -> torch.Tensor:
    """Per-head k-NN classification accuracy of query frames against labelled references.

    Queries are processed in chunks, one batched matrix product over all heads per
    chunk ((H, A, R) scores, A = ``max_chunk_elements // (H R)``). The predicted field is the majority label among the k nearest references (ties
    go to the label whose neighbours rank higher).

    Args:
        query_emb: (H, Q, E).  ref_emb: (H, R, E).
        query_labels: (H, Q) long.  ref_labels: (H, R) long.
        k: neighbours voting.
        max_chunk_elements: size of one (H, A, R) block.

    Returns:
        (H,) float accuracy in [0, 1].
    """
    h, q, _ = query_emb.shape
    r = ref_emb.shape[1]
    if ref_emb.shape[0] != h or query_labels.shape != (h, q) or ref_labels.shape != (h, r):
        raise ValueError(
            f"shapes disagree: query_emb {tuple(query_emb.shape)}, ref_emb {tuple(ref_emb.shape)}, "
            f"query_labels {tuple(query_labels.shape)}, ref_labels {tuple(ref_labels.shape)}"
        )
    k = min(k, r)
    correct = query_emb.new_zeros(h)
    n_labels = int(max(ref_labels.max(), query_labels.max())) + 1
    rows = max(1, max_chunk_elements // max(1, h * r))
    # rank weights 1 + eps * (k - rank): counts decide, earlier ranks break ties
    w = 1.0 + 1e-3 * torch.arange(k, 0, -1, device=query_emb.device, dtype=query_emb.dtype) / k
    sq_r = (ref_emb * ref_emb).sum(-1).unsqueeze(1)  # (H, 1, R)
    ref_t = ref_emb.transpose(1, 2)  # (H, E, R)
    block = query_emb.new_empty(h * min(rows, q) * r)  # reused by every chunk (page faults)
    for s in range(0, q, rows):
        a = min(rows, q - s)
        # |q|^2 is constant along a row and does not change its ranking: |r|^2 - 2 q.r
        d = matmul.baddbmm(sq_r, query_emb[:, s : s + rows], ref_t, alpha=-2.0,
                           out=block[: h * a * r].view(h, a, r))  # (H, A, R)
        # k = 1: min is a single pass (topk's running best degrades on rows that fall
        # steadily toward the query's place, as they do along a route)
        nn_idx = d.argmin(dim=2, keepdim=True) if k == 1 else d.topk(k, dim=2, largest=False).indices  # (H, A, k)
        nn_lab = ref_labels.gather(1, nn_idx.reshape(h, -1)).reshape(nn_idx.shape)  # (H, A, k)
        votes = query_emb.new_zeros(h, nn_idx.shape[1], n_labels)
        votes.scatter_add_(2, nn_lab, w.expand_as(nn_lab).contiguous())
        pred = votes.argmax(-1)  # (H, A)
        correct += (pred == query_labels[:, s : s + rows]).to(correct.dtype).sum(1)
    return correct / q


class HeadTrainer(L.LightningModule):
    """Trains a :class:`HeadBank` on the reference features with an LMNN loss.

    Args:
        bank: the heads (one per tiling, same keys and order as ``tilings``).
        loss: the loss (objective and impostor search).
        features: (R, P) reference features.
        tilings: the H tilings, whose (R,) labels define the place fields.
        refresh: when impostor candidates are searched again (with ``loss.max_candidates`` set).
        optimizer: ``params -> Optimizer`` (a ``_partial_`` from config); Adam(lr=1e-2) by default.
        val_every: held-out split, see :func:`split_reference`.
        val_knn_k: k of the validation k-NN accuracy.
        extra_state: free dict saved with every checkpoint (the pipeline puts its PCA state here).
        fingerprint: identity of the inputs; a resumed checkpoint must carry the same one.
    """

    def __init__(
        self,
        bank: HeadBank,
        loss: LMNNLoss,
        features: torch.Tensor,
        tilings: Sequence[Tiling],
        *,
        refresh: RefreshSchedule | None = None,
        optimizer: OptimizerFactory = DEFAULT_OPTIMIZER,
        val_every: int = 5,
        val_knn_k: int = 1,
        extra_state: dict[str, Any] | None = None,
        fingerprint: str = "",
        views: torch.Tensor | None = None,
        shrinkage: Sequence[float] | None = None,
        shrinkage_by: str = "head",
        anchor_views: str = "all",
        shrinkage_rule: str = "best",
        single_frame_rule: str = "one_se",
    ) -> None:
        super().__init__()
        self.save_hyperparameters(
            ignore=["bank", "loss", "features", "tilings", "refresh", "optimizer", "extra_state", "views"]
        )
        if features.ndim != 2 or features.shape[1] != bank.in_dim:
            raise ValueError(
                f"features must be (R, {bank.in_dim}) for this bank, got {tuple(features.shape)}"
            )
        keys = [t.key for t in tilings]
        if keys != bank.keys:
            raise ValueError(f"tilings {keys} do not match the bank's heads {bank.keys}")
        r = features.shape[0]
        for t in tilings:
            if t.labels.shape != (r,):
                raise ValueError(f"tiling {t.key} has {tuple(t.labels.shape)} labels, expected ({r},)")
        self.bank = bank
        self.loss = loss
        self.refresh = RefreshSchedule() if refresh is None else refresh
        self.tilings = list(tilings)
        self.optimizer_factory = optimizer
        self.extra_state: dict[str, Any] = dict(extra_state or {})
        self.fingerprint = fingerprint
        if views is not None and (views.ndim != 3 or tuple(views.shape[1:]) != tuple(features.shape)):
            raise ValueError(
                f"views must be (V, {r}, {features.shape[1]}) (the reference frames under V other "
                f"conditions), got {tuple(views.shape)}"
            )
        if views is not None and loss.search != "nearest":
            raise ValueError("training with views needs LMNNLoss(search='nearest') (impostors among the "
                             f"original frames only), got search={loss.search!r}")
        grid = (1.0,) if shrinkage is None else tuple(float(a) for a in shrinkage)
        if not grid or any(not 0.0 <= a <= 1.0 for a in grid):
            raise ValueError(f"shrinkage must be a non-empty list of values in [0, 1], got {shrinkage!r}")
        self.shrinkage_grid = tuple(sorted(set(grid)))
        if shrinkage_by not in ("head", "scale", "all"):
            raise ValueError(f"shrinkage_by must be 'head', 'scale' or 'all', got {shrinkage_by!r}")
        if anchor_views not in ("all", "other"):
            raise ValueError(f"anchor_views must be 'all' or 'other', got {anchor_views!r}")
        self.shrinkage_by = shrinkage_by
        for name, rule in (("shrinkage_rule", shrinkage_rule), ("single_frame_rule", single_frame_rule)):
            if rule not in SHRINKAGE_RULES:
                raise ValueError(f"{name} must be one of {SHRINKAGE_RULES}, got {rule!r}")
        self.shrinkage_rule = shrinkage_rule
        self.single_frame_rule = single_frame_rule
        train_idx, val_idx = split_reference(r, val_every)
        labels = torch.stack([t.labels for t in tilings])  # (H, R)
        all_x = features.unsqueeze(0) if views is None else torch.cat([features.unsqueeze(0), views.to(features)])
        n_views = all_x.shape[0]  # V + 1: the reference itself is view 0
        # Training frames, view by view: (V + 1) N_train rows. Targets and impostors are
        # view-0 frames; every view's frames are anchors (see on_fit_start).
        train_view = torch.arange(n_views).repeat_interleave(train_idx.numel())
        # Held-out queries: the other views of the held-out frames when there are views
        # (cross-condition), else the held-out frames; matched against view-0 training frames.
        val_views = all_x[1:] if n_views > 1 else all_x
        # Inputs are not checkpointed (they are the pipeline's); they follow the module's device.
        self.register_buffer("train_x", all_x[:, train_idx].reshape(-1, features.shape[1]).detach().clone(),
                             persistent=False)
        self.register_buffer("train_labels", labels[:, train_idx].repeat(1, n_views).clone(), persistent=False)
        self.register_buffer("train_view", train_view, persistent=False)
        # anchors: every training frame, or (anchor_views="other", with views) only the other
        # views' frames, so that the loss is the query's task alone: find the original frames
        anchor_mask = train_view.ne(0) if anchor_views == "other" and n_views > 1 else torch.ones_like(train_view, dtype=torch.bool)
        self.register_buffer("anchor_index", anchor_mask.nonzero().squeeze(1), persistent=False)
        # heads whose shrinkage is chosen together: (H,) group ids
        sizes = torch.tensor([t.scale.size for t in tilings], dtype=torch.float64)
        groups = {"head": torch.arange(len(tilings)), "scale": torch.unique(sizes, return_inverse=True)[1],
                  "all": torch.zeros(len(tilings), dtype=torch.long)}[shrinkage_by]
        self.register_buffer("shrinkage_groups", groups, persistent=False)
        self.register_buffer("val_x", val_views[:, val_idx].reshape(-1, features.shape[1]).detach().clone(),
                             persistent=False)
        self.register_buffer("val_labels", labels[:, val_idx].repeat(1, val_views.shape[0]).clone(),
                             persistent=False)
        # Per-head shrinkage toward the Euclidean metric chosen on the held-out queries
        # (checkpointed: the heads of a checkpoint are the shrunk ones, see load_head_checkpoint).
        self.register_buffer("shrink_alpha", torch.ones(bank.n_heads))
        # The shrinkage single-frame matching uses (``single_frame_rule``): one frame has no
        # window to average its errors over, so it takes the metric nearer Euclidean.
        self.register_buffer("single_frame_alpha", torch.ones(bank.n_heads))
        self.n_views = n_views
        self.register_buffer("targets", torch.empty(0, dtype=torch.long), persistent=False)
        self.register_buffer("candidates", torch.empty(0, dtype=torch.long), persistent=False)
        self._candidate_epoch = -1  # epoch of the latest candidate search
        self._candidate_L: torch.Tensor | None = None  # (H, E, P) metric of that search
        self._refresh_interval = self.refresh.every  # epochs from the latest search to the next
        self._train_emb_cache: tuple[int, torch.Tensor] | None = None  # (global_step, (H, N, E))
        self._euclidean_accuracy: torch.Tensor | None = None  # (H,) held-out accuracy at shrinkage 0

    @property
    def n_train(self) -> int:
        """Number of training frames, all views."""
        return self.train_x.shape[0]

    @property
    def n_anchors(self) -> int:
        """Number of anchor frames (batches index them)."""
        return self.anchor_index.numel()

    @property
    def database(self) -> torch.Tensor | None:
        """(N,) bool: training frames that may be targets and impostors (view 0); None: all."""
        return None if self.n_views == 1 else self.train_view.eq(0)

    def on_fit_start(self) -> None:
        # Target neighbours are fixed once, in the input space (Euclidean on features):
        # with views, the nearest original frames of the same field (cross-condition pairs).
        self.targets = select_target_neighbours(self.train_x, self.train_labels, self.loss.k_targets,
                                                allowed=self.database)
        if self._candidate_L is not None:  # resumed: the set in use when the checkpoint was written
            with torch.no_grad():
                emb = torch.einsum("np,hep->hne", self.train_x, self._candidate_L.to(self.train_x))
            self._set_candidates(self.loss.find_candidates(emb, self.train_labels, self.targets,
                                                           database=self.database),
                                 self._candidate_epoch, log_it=False)
        if self.global_step == 0:
            acc = self.heldout_accuracy()
            log.info("held-out %d-NN place-field accuracy at start: %.4f (mean over %d heads)",
                     self.hparams.val_knn_k, float(acc.mean()), len(acc))

    @property
    def uses_candidates(self) -> bool:
        """Whether steps evaluate hinges on impostor candidates (``loss.max_candidates`` set)."""
        return self.loss.max_candidates is not None

    @property
    def refresh_interval(self) -> int:
        """Epochs between candidate searches now (``refresh.every`` unless adapted)."""
        return self._refresh_interval

    def _refresh_due(self, epoch: int) -> bool:
        return self.refresh.is_due(epoch, self._candidate_epoch, self._refresh_interval)

    def _train_embedding(self) -> torch.Tensor:
        """(H, N, E) training-frame embeddings on the current metric, without a graph."""
        if self._train_emb_cache is not None and self._train_emb_cache[0] == self.global_step:
            return self._train_emb_cache[1]
        with torch.no_grad():
            return self.bank.embed(self.train_x)

    def _set_candidates(self, found: ImpostorCandidates, epoch: int, log_it: bool = True) -> None:
        self.candidates = found.index
        self._candidate_epoch = epoch
        self._candidate_L = self.bank.L.detach().clone()
        if not log_it:
            return
        # staleness of the set just replaced, measured on the metric it was used up to
        self._refresh_interval = self.refresh.next_interval(self._refresh_interval, found)
        active = max(1, found.n_active)
        stats = {"train/candidates": float(found.index.shape[-1]),
                 "train/candidate_overflow": found.n_overflow / max(1, found.index.shape[0] * found.index.shape[1]),
                 "train/refresh_every": float(self.refresh_interval)}
        if found.n_missed is not None:
            stats["train/impostors_missed"] = found.n_missed / active
        if found.n_missed_previous is not None:
            stats["train/impostors_missed_previous"] = found.n_missed_previous / active
        self.log_dict(stats, on_step=False, on_epoch=True, batch_size=1)
        log.info("epoch %d: impostor candidates K=%d, %d active hinge terms, missed %s (cap hit "
                 "in %d rows), missed by the previous set %s; next search in %d epochs", epoch,
                 found.index.shape[-1], found.n_active, found.n_missed, found.n_overflow,
                 found.n_missed_previous, self.refresh_interval)

    def on_train_epoch_start(self) -> None:
        if self.uses_candidates and self._refresh_due(self.current_epoch):
            previous = self.candidates if self.candidates.numel() else None
            found = self.loss.find_candidates(self._train_embedding(), self.train_labels, self.targets,
                                              previous=previous, database=self.database)
            self._set_candidates(found, self.current_epoch)
        self._train_emb_cache = None

    def heldout_accuracy(self, *, choose_shrinkage: bool = False) -> torch.Tensor:
        """(H,) k-NN accuracy of the held-out queries against the view-0 training frames.

        Args:
            choose_shrinkage: also try every shrinkage of the grid toward the Euclidean
                metric, keep each head's choice in ``shrink_alpha`` and return its accuracy:
                the best (ties: the smaller shrinkage, i.e. the metric nearer Euclidean), or
                with ``shrinkage_rule="one_se"`` the smallest within one standard error of it.
                False: the accuracy of the metrics as trained (alpha 1).
        """
        with torch.no_grad():
            train_emb = self.bank.embed(self.train_x)
            if self.uses_candidates and self._refresh_due(self.current_epoch + 1):
                self._train_emb_cache = (self.global_step, train_emb)  # reused by the next search
            db = self.database
            db_labels = self.train_labels if db is None else self.train_labels[:, db]
            if not choose_shrinkage:
                return self._accuracy_at(1.0, train_emb, db, db_labels)
            g = self.shrinkage_groups
            group_size = torch.bincount(g)
            accs, choices = [], []
            for alpha in self.shrinkage_grid:
                acc = self._accuracy_at(alpha, train_emb, db, db_labels)
                # heads chosen together compare their mean accuracy
                group_acc = torch.zeros(int(g.max()) + 1, dtype=acc.dtype, device=acc.device)
                group_acc.index_add_(0, g, acc)
                group_acc /= group_size.to(acc)
                accs.append(acc)
                choices.append(group_acc[g])
            acc, choice = torch.stack(accs), torch.stack(choices)  # (A, H), grid ascending
            n_queries = self.val_labels.shape[1] * group_size[g]  # (H,) held-out queries of each choice
            alphas = torch.tensor(self.shrinkage_grid, dtype=self.shrink_alpha.dtype, device=acc.device)
            pick = _pick_shrinkage(choice, n_queries, self.shrinkage_rule)
            self.shrink_alpha.copy_(alphas[pick].to(self.shrink_alpha))
            self.single_frame_alpha.copy_(alphas[_pick_shrinkage(choice, n_queries, self.single_frame_rule)]
                                          .to(self.single_frame_alpha))
            return acc.gather(0, pick[None]).squeeze(0)

    def _accuracy_at(self, alpha: float, train_emb: torch.Tensor, db: torch.Tensor | None,
                     db_labels: torch.Tensor) -> torch.Tensor:
        """(H,) held-out k-NN accuracy of the heads shrunk by ``alpha`` toward Euclidean."""
        if alpha == 0.0:
            # the Euclidean metric (any scale of I ranks alike) does not change: computed once
            if self._euclidean_accuracy is None:
                db_x = self.train_x if db is None else self.train_x[db]
                h = self.bank.n_heads
                e = self.bank.out_dim
                self._euclidean_accuracy = knn_accuracy(
                    self.val_x[None, :, :e].expand(h, -1, -1), db_x[None, :, :e].expand(h, -1, -1),
                    self.val_labels, db_labels, k=self.hparams.val_knn_k)
            return self._euclidean_accuracy.to(self.val_x.device)
        if alpha == 1.0:
            db_emb = train_emb if db is None else train_emb[:, db]
            val_emb = self.bank.embed(self.val_x)
        else:
            L = shrink_toward_euclidean(self.bank.L.detach(), alpha).to(self.val_x)
            db_emb = torch.einsum("np,hep->hne", self.train_x if db is None else self.train_x[db], L)
            val_emb = torch.einsum("np,hep->hne", self.val_x, L)
        return knn_accuracy(val_emb, db_emb, self.val_labels, db_labels, k=self.hparams.val_knn_k)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        batch = batch[0] if isinstance(batch, (list, tuple)) else batch  # (A,) positions among the anchors
        anchors = self.anchor_index[batch.to(self.anchor_index.device)]  # (A,) training-frame indices
        candidates = self.candidates if self.uses_candidates else None
        if self.n_views > 1:
            # Targets and impostors are view-0 frames, the first D rows: embed those and the
            # batch's anchors only, (H, D + A, E), not every view's frames.
            d = int(self.database.sum())
            rows = torch.cat([torch.arange(d, device=anchors.device), anchors])
            emb = self.bank.embed(self.train_x[rows])
            pad = lambda t: torch.cat([t[:, :d], t[:, anchors]], dim=1)  # noqa: E731  rows as in emb
            loss = self.loss(emb, pad(self.train_labels), pad(self.targets),
                             anchors=torch.arange(d, d + anchors.numel(), device=anchors.device),
                             candidates=pad(candidates))
        else:
            emb = self.bank.embed(self.train_x)  # (H, N, E)
            loss = self.loss(emb, self.train_labels, self.targets, anchors=anchors, candidates=candidates)
        self.log("train/loss", loss, prog_bar=True, on_step=False, on_epoch=True,
                 batch_size=anchors.numel())
        return loss

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        acc = self.heldout_accuracy(choose_shrinkage=True)
        self.log("val/knn_acc", acc.mean(), prog_bar=True, batch_size=1)
        if len(self.shrinkage_grid) > 1:
            self.log("val/shrinkage", self.shrink_alpha.mean(), batch_size=1)
        for key, a in zip(self.bank.keys, acc):
            self.log(f"val/knn_acc/{key}", a, batch_size=1)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return self.optimizer_factory(self.bank.parameters())

    def checkpoint_meta(self) -> dict[str, Any]:
        """Everything needed to rebuild the heads without the training inputs."""
        return {
            "format": CHECKPOINT_FORMAT,
            "scales": [{"size": s.size, "offsets": s.offsets} for s in self.bank.scales],
            "unit": self.tilings[0].unit,
            "keys": list(self.bank.keys),
            "in_dim": self.bank.in_dim,
            "out_dim": self.bank.out_dim,
            "tilings": [
                {"key": t.key, "size": t.scale.size, "m": t.m, "offset": t.offset, "n_fields": t.n_fields}
                for t in self.tilings
            ],
            "labels": torch.stack([t.labels for t in self.tilings]).cpu(),  # (H, R)
            "loss": {"class": type(self.loss).__name__, **_loss_hparams(self.loss)},
            "refresh": asdict(self.refresh),
            "shrinkage_grid": list(self.shrinkage_grid),
            "views": self.n_views,
            "fingerprint": self.fingerprint,
            "extra_state": self.extra_state,
        }

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["mspr_heads"] = self.checkpoint_meta()
        if self._candidate_L is not None:
            checkpoint["mspr_candidates"] = {"epoch": self._candidate_epoch, "L": self._candidate_L.cpu(),
                                             "interval": self._refresh_interval}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        meta = checkpoint.get("mspr_heads")
        if meta is None:
            raise ValueError("checkpoint has no 'mspr_heads' block: not written by HeadTrainer")
        state = checkpoint.get("state_dict")
        if isinstance(state, dict) and "shrink_alpha" in state and "single_frame_alpha" not in state:
            state["single_frame_alpha"] = state["shrink_alpha"].clone()  # written before single-frame shrinkage
        if meta["in_dim"] != self.bank.in_dim:
            raise ValueError(
                f"checkpoint heads take {meta['in_dim']}-d features, the current features are "
                f"{self.bank.in_dim}-d"
            )
        if meta["keys"] != self.bank.keys:
            raise ValueError(f"checkpoint heads {meta['keys']} differ from {self.bank.keys}")
        if self.fingerprint and meta.get("fingerprint") != self.fingerprint:
            raise ValueError(
                "checkpoint was trained on other inputs (features, tilings or settings); "
                "use another output_dir or resume=False"
            )
        if not self.extra_state:  # extra state given for this run wins over the stored one
            self.extra_state = dict(meta.get("extra_state") or {})
        cand = checkpoint.get("mspr_candidates")
        if cand is not None:
            self._candidate_epoch = int(cand["epoch"])
            self._candidate_L = cand["L"]
            self._refresh_interval = cand.get("interval") or self.refresh.every


def _loss_hparams(loss: torch.nn.Module) -> dict[str, Any]:
    return {k: v for k, v in vars(loss).items() if not k.startswith("_") and k != "training" and isinstance(v, (int, float, str, bool))}


def _pick_shrinkage(choice: torch.Tensor, n_queries: torch.Tensor, rule: str) -> torch.Tensor:
    """(H,) long index into the shrinkage grid of each head's alpha.

    Args:
        choice: (A, H) held-out accuracy of each alpha of the ascending grid, per head (a
            group's mean for heads chosen together).
        n_queries: (H,) held-out queries behind each head's accuracy.
        rule: "best": the best accuracy, the smallest alpha on ties; "one_se": the smallest
            alpha within one binomial standard error sqrt(p (1 - p) / n) of the best. The
            validation views only stand in for the query's condition: of the metrics they
            cannot tell apart, it takes the one nearest Euclidean.
    """
    top = choice.max(0).values  # (H,)
    if rule == "one_se":
        top = top - torch.sqrt(top * (1 - top) / n_queries.to(top))
    return (choice >= top).to(torch.uint8).argmax(0)  # the first (smallest) alpha that qualifies
