"""Streaming pre-training source: samples rendered from MetaWorld while the model trains.

The disk builder (:mod:`clar_rl.data._pretrain`) stays the way to make CPU-reproducible data sets;
this source removes its disk ceiling. It runs the builder's :func:`~clar_rl.data._pretrain.render_episodes`,
so a streamed batch has exactly the keys, shapes and dtypes of ``PretrainDataset(...)[idx]``, on the
render device. What differs (:class:`~clar_rl.data._pretrain_config.StreamConfig`): episodes without
end, in chunks of ``worlds`` episodes, one task after the other; every episode holds its camera
set(s) for its whole length; a fraction of the episodes acts at random; ``mix_chunks`` chunks are
pooled and shuffled.

Seeds: training episode ``k`` of a task starts from, and is perturbed by, the builder's streams of
its episode ``k``; DDP rank ``r`` of ``w`` runs episodes ``k = r, r + w, ...``. Held-out episodes
(:meth:`StreamingPretrainSource.held_out`) come from separate streams, never seen in training, and
depend on the config's data fields and ``n`` alone.

:class:`PrefetchQueue` runs a batch iterator in a background thread; :class:`StreamData` is what the
trainer indexes (``get_batch``); :func:`stream_training_data` is the recipe's ``data.source=stream`` hook.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from clar_rl.data._pretrain import (_STREAM_ACTIONS, _STREAM_CAMERAS, EpisodePlan, _episode_seed, _rng, _TaskRollouts,
                                    render_episodes, sample_cameras)
from clar_rl.data._pretrain_config import StreamConfig

#: ``data.source`` of the pre-training recipe.
DATA_SOURCES = ("disk", "stream")

# Extra seed words of the stream (the builder's streams are 1-3).
_STREAM_RANDOM_EPISODE = 4
_STREAM_SHUFFLE = 5
_HELD_OUT = 6  # inserted after the episode number: held-out episodes have streams of their own


def _words(k: int, held_out: bool) -> tuple[int, ...]:
    """The seed words of episode ``k`` after the task's."""
    return (k, _HELD_OUT) if held_out else (k,)


class StreamingPretrainSource:
    """Pre-training samples rendered from MetaWorld rollouts, without end.

    Args:
        cfg: :class:`StreamConfig` (or a mapping of its fields).
        device: render device (``None``: ``cuda`` when Warp sees a GPU, else ``cpu``); physics runs
            there too on the warp backend; samples are produced there.
        rank, world_size: DDP rank of this source (ranks roll out disjoint episodes).

    Use :meth:`batches` (endless shuffled batches), :meth:`chunks` (unshuffled), :meth:`held_out` (a
    fixed validation set), :meth:`start_at` (a resumed run), :meth:`close`. Sample ``s`` of an
    episode: frame ``s // views_per_episode``, camera set ``s % views_per_episode``.
    """

    def __init__(self, cfg: StreamConfig | Mapping[str, Any] | None = None, *, device: str | None = None,
                 rank: int = 0, world_size: int = 1) -> None:
        from clar_rl.envs import default_render_device

        self.cfg = cfg if isinstance(cfg, StreamConfig) else StreamConfig.from_dict(cfg or {})
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        self.device = device or default_render_device()
        self.data_cfg = self.cfg.data_config().resolved(self.device)
        self.rank, self.world_size = int(rank), int(world_size)
        self._rollouts: dict[str, _TaskRollouts] = {}
        self._next_episode = [self.rank] * len(self.tasks)  # next training episode per task
        self._next_task = 0
        self._started = False  # a chunk was rolled out: the episode numbering is fixed
        self._held_out: TensorDict | None = None
        self._lock = threading.Lock()  # one rollout at a time: held_out() may run beside a background producer

    # ------------------------------------------------------------------ metadata
    @property
    def tasks(self) -> tuple[str, ...]:
        """Task names; ``task_id`` indexes this list."""
        return self.data_cfg.tasks

    @property
    def backend(self) -> str:
        """The physics that runs (``cpu | warp``, resolved)."""
        return self.data_cfg.backend

    def task_records(self) -> list[dict[str, Any]]:
        """``[{name, descriptions}]``, as a data set's manifest lists its tasks."""
        from clar_rl.envs import TASK_DESCRIPTIONS

        return [{"name": t, "descriptions": list(TASK_DESCRIPTIONS.get(t, []))} for t in self.tasks]

    # ------------------------------------------------------------------ episodes
    def episode_cameras(self, task: str, k: int, held_out: bool = False) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The camera sets of episode ``k`` of ``task``: ``views_per_episode`` x ``(cam_xpos (V, 3),
        cam_xmat (V, 3, 3))`` float32, world metres, drawn by the builder's ``sample_cameras``."""
        cfg, V = self.cfg, self.cfg.num_views
        rng = _rng(cfg.seed, task, *_words(k, held_out), _STREAM_CAMERAS)
        pos, mat = sample_cameras(rng, V * cfg.views_per_episode, cfg.camera)
        return [(pos[j * V:(j + 1) * V], mat[j * V:(j + 1) * V]) for j in range(cfg.views_per_episode)]

    def is_random_episode(self, task: str, k: int, held_out: bool = False) -> bool:
        """Whether episode ``k`` of ``task`` acts uniformly at random throughout."""
        rng = _rng(self.cfg.seed, task, *_words(k, held_out), _STREAM_RANDOM_EPISODE)
        return bool(rng.random() < self.cfg.random_action_frac)

    def episode_plan(self, task: str, k: int, held_out: bool = False) -> EpisodePlan:
        """The plan of episode ``k`` of ``task``: every frame kept, from the episode's camera sets.
        A training episode's env seed and action stream are the builder's episode ``k``'s."""
        words = _words(k, held_out)
        return EpisodePlan(_episode_seed(self.cfg.seed, task, *words), _rng(self.cfg.seed, task, *words, _STREAM_ACTIONS),
                           dict.fromkeys(range(self.cfg.frames_per_episode), self.episode_cameras(task, k, held_out)),
                           self.is_random_episode(task, k, held_out))

    def _rollouts_of(self, task: str) -> _TaskRollouts:
        if task not in self._rollouts:
            # one per task, kept: a warp env's set-up (model upload, graph capture) is paid once
            self._rollouts[task] = _TaskRollouts(self.data_cfg, self.device, self.cfg.worlds)
        return self._rollouts[task]

    def rollout(self, task_id: int, episodes: list[int], held_out: bool = False) -> TensorDict:
        """The samples of ``episodes`` (at most ``worlds``) of task ``task_id``, episode-major
        (``len(episodes) * samples_per_episode``), on the render device."""
        if len(episodes) > self.cfg.worlds:
            raise ValueError(f"{len(episodes)} episodes exceed worlds={self.cfg.worlds}")
        task, cfg = self.tasks[task_id], self.cfg
        plans = [self.episode_plan(task, k, held_out) for k in episodes]
        with self._lock:
            order, out = render_episodes(self.data_cfg, task_id, plans, self._rollouts_of(task), cfg.frames_per_episode - 1)
        rank = [i * cfg.samples_per_episode + f * cfg.views_per_episode + j for i, f, j in order]
        return out[torch.as_tensor(np.argsort(rank), device=out.device)]

    def start_at(self, episode: int) -> None:
        """Number this rank's training episodes from ``episode`` (per task: ``episode + rank``, then
        every ``world_size``-th) instead of 0 (a resumed run); only before the first chunk."""
        from clar_rl.core import check_int

        check_int("episode", episode, low=0)
        if self._started:
            raise RuntimeError("start_at() must come before the first chunk is rolled out")
        self._next_episode = [episode + self.rank] * len(self.tasks)

    def chunks(self) -> Iterator[TensorDict]:
        """Endless: one chunk of ``worlds`` new training episodes per task in turn (unshuffled)."""
        self._started = True
        while True:
            t = self._next_task
            k0 = self._next_episode[t]
            ks = [k0 + i * self.world_size for i in range(self.cfg.worlds)]
            self._next_episode[t] = k0 + self.cfg.worlds * self.world_size
            self._next_task = (t + 1) % len(self.tasks)
            yield self.rollout(t, ks)

    def batches(self, batch_size: int) -> Iterator[TensorDict]:
        """Endless shuffled batches of ``batch_size``: ``mix_chunks`` chunks pooled (with what the
        previous pool left over), permuted by a generator seeded by ``(seed, rank, pool)``."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        chunks, left, pool = self.chunks(), None, 0
        while True:
            parts = ([left] if left is not None else []) + [next(chunks) for _ in range(self.cfg.mix_chunks)]
            samples = torch.cat(parts)
            words = np.random.SeedSequence([self.cfg.seed, self.rank, pool, _STREAM_SHUFFLE]).generate_state(1)[0]
            perm = torch.randperm(len(samples), generator=torch.Generator().manual_seed(int(words)))
            samples = samples[perm.to(samples.device)]
            full = len(samples) // batch_size * batch_size
            for b in range(0, full, batch_size):
                yield samples[b:b + batch_size]
            left = samples[full:] if full < len(samples) else None
            pool += 1

    # ------------------------------------------------------------------ validation
    def held_out(self, n: int) -> TensorDict:
        """A fixed validation set of ``n`` samples (a copy, on the render device), never seen in
        training: the samples, in order, of held-out episodes ``j = 0, 1, ...`` (episode ``j // T`` of
        task ``j % T`` on the held-out streams). Identical across calls, processes and ranks;
        computed once, extended when a later call asks for more."""
        if n < 1:
            raise ValueError(f"held_out needs n >= 1, got {n}")
        have = 0 if self._held_out is None else len(self._held_out)
        if n > have:
            T, per = len(self.tasks), self.cfg.samples_per_episode
            episodes = math.ceil(n / per)
            by_episode: dict[int, TensorDict] = {}
            for t in range(T):
                ks = list(range((episodes - t + T - 1) // T))  # episodes j = k * T + t < episodes
                for chunk in (ks[c:c + self.cfg.worlds] for c in range(0, len(ks), self.cfg.worlds)):
                    samples = self.rollout(t, chunk, held_out=True)
                    by_episode.update({k * T + t: samples[i * per:(i + 1) * per] for i, k in enumerate(chunk)})
            self._held_out = torch.cat([by_episode[j] for j in range(episodes)])
        return self._held_out[:n].clone()

    def close(self) -> None:
        for r in self._rollouts.values():
            r.close()
        self._rollouts = {}


class PrefetchQueue:
    """Items of ``make_iter()`` produced in a background thread, at most ``maxsize`` ahead. On a CUDA
    ``device`` the producer works on a stream of its own and synchronises the device before it hands
    an item over. An exception in the producer is raised by the consumer's next :meth:`get`.

    Counters (for benchmarks): ``produced``, ``consumed``, ``consumer_wait_s`` (seconds :meth:`get`
    waited), ``producer_blocked_s`` (seconds the producer waited for room).
    """

    _DONE = object()

    def __init__(self, make_iter: Any, maxsize: int = 2, *, device: str | torch.device | None = None) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._queue: queue.Queue = queue.Queue(maxsize=self.maxsize)
        self._stop = threading.Event()
        self._device = torch.device(device) if device is not None else None
        self.produced = self.consumed = 0
        self.consumer_wait_s = self.producer_blocked_s = 0.0
        self._finished = False
        self._thread = threading.Thread(target=self._run, args=(make_iter,), name="clar-stream-producer", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        t0 = time.perf_counter()
        while not self._stop.is_set():
            with contextlib.suppress(queue.Full):
                self._queue.put(item, timeout=0.05)
                self.producer_blocked_s += time.perf_counter() - t0
                return True
        return False

    def _run(self, make_iter: Any) -> None:
        cuda = self._device is not None and self._device.type == "cuda"
        try:
            if cuda:
                torch.cuda.set_device(self._device)  # a new thread starts on device 0
            stream = torch.cuda.Stream(self._device) if cuda else None
            with torch.cuda.stream(stream) if cuda else contextlib.nullcontext():
                it = iter(make_iter() if callable(make_iter) else make_iter)
                while not self._stop.is_set():
                    try:
                        item = next(it)
                    except StopIteration:
                        break
                    if cuda:
                        # Warp launches on its own streams: wait for everything, not one stream
                        torch.cuda.synchronize(self._device)
                    self.produced += 1
                    if not self._put(item):
                        return
        except BaseException as err:  # handed to the consumer (an item is never an exception), raised there
            self._put(err)
            return
        self._put(self._DONE)

    def get(self) -> Any:
        """The next item (waits for it); ``StopIteration`` once the producer has finished."""
        if self._finished:
            raise StopIteration
        t0 = time.perf_counter()
        item = self._queue.get()
        self.consumer_wait_s += time.perf_counter() - t0
        if item is self._DONE:
            self._finished = True
            raise StopIteration
        if isinstance(item, BaseException):
            self._finished = True
            raise item
        self.consumed += 1
        if self._device is not None and self._device.type == "cuda":
            # made on the producer's stream, used on the consumer's: the caching allocator must not
            # hand the memory back to the producer before the consumer's queued kernels are done
            current = torch.cuda.current_stream(self._device)
            leaves = item.values(include_nested=True, leaves_only=True) if hasattr(item, "batch_size") else (
                [item] if isinstance(item, torch.Tensor) else [])
            for t in leaves:
                if t.is_cuda:
                    t.record_stream(current)
        return item

    def __iter__(self) -> Iterator[Any]:
        return self

    def __next__(self) -> Any:
        return self.get()

    def qsize(self) -> int:
        return self._queue.qsize()

    def close(self, timeout: float | None = None) -> None:
        """Stop the producer (after the item it is making) and wait for its thread (``timeout``
        seconds; ``None``: until it has stopped, so nothing else shares its source afterwards)."""
        self._stop.set()
        while True:  # unblock a producer waiting for room
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


class StreamData:
    """A streaming source as the trainer's data: ``get_batch(idx)`` returns the next streamed batch of
    ``batch_size`` (the trainer's per-rank batch; the indices only fix its size); ``len()`` is a nominal
    epoch of ``epoch_batches`` batches; ``prefetch``: batches produced ahead in a background thread (0:
    in ``get_batch``). The stream starts at the first batch asked for (after :meth:`resume_at`).
    """

    def __init__(self, source: StreamingPretrainSource, batch_size: int, *, prefetch: int = 2,
                 epoch_batches: int = 1000) -> None:
        self.source, self.batch_size = source, int(batch_size)
        self._len = self.batch_size * source.world_size * int(epoch_batches)
        self._prefetch = int(prefetch)
        self._group: Callable[[TensorDict], TensorDict] | None = None
        self._iter: Any = None  # started by the first get_batch (after resume_at)

    def set_group(self, group: Callable[[TensorDict], TensorDict] | None) -> None:
        """``batch -> batch`` applied where each batch is produced (the producer thread when
        prefetching), e.g. ``CLARPretrainer.add_group_indices``; only before the first batch."""
        if self._iter is not None:
            raise RuntimeError("set_group() must come before the first batch")
        self._group = group

    def _batches(self) -> Iterator[TensorDict]:
        for batch in self.source.batches(self.batch_size):
            yield batch if self._group is None else self._group(batch)

    def __len__(self) -> int:
        return self._len

    def _start(self) -> Any:
        dev = torch.device(self.source.device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        self._iter = PrefetchQueue(self._batches, self._prefetch, device=dev) if self._prefetch > 0 else self._batches()
        return self._iter

    def resume_at(self, step: int) -> int:
        """Called by the trainer before the first batch with the step the run starts at: moves the
        source's first training episode (returned) past every episode ``step`` steps can have
        rendered (each gives at least one sample; prefetched batches and pooled chunks included)."""
        if self._iter is not None:
            raise RuntimeError("resume_at() must come before the first batch")
        if step == 0:
            return 0
        c = self.source.cfg
        ahead = (step + self._prefetch + 1) * self.batch_size + (c.mix_chunks + 1) * c.worlds
        first = ahead * self.source.world_size
        self.source.start_at(first)
        return first

    def get_batch(self, idx: torch.Tensor) -> TensorDict:
        if len(idx) != self.batch_size:
            raise ValueError(f"the stream makes batches of {self.batch_size} samples, {len(idx)} were asked for")
        return next(self._iter if self._iter is not None else self._start())

    def held_out(self, n: int) -> TensorDict:
        """:meth:`StreamingPretrainSource.held_out`, in the caller's thread."""
        return self.source.held_out(n)

    @property
    def prefetcher(self) -> PrefetchQueue | None:
        return self._iter if isinstance(self._iter, PrefetchQueue) else None

    def close(self) -> None:
        if isinstance(self._iter, PrefetchQueue):
            self._iter.close()
        self.source.close()


def stream_training_data(cfg: Mapping[str, Any]) -> tuple[StreamData, list[dict[str, Any]]]:
    """The pre-training recipe's data for ``data.source=stream``: ``(StreamData, task records)``.

    Reads, from the run config as plain data, ``data.stream`` (:class:`StreamConfig` fields plus
    ``device`` and ``prefetch``), ``data.num_points`` when the stream's is unset, and
    ``optim.batch_size``; under torchrun on CUDA, rank ``r`` renders on ``cuda:<LOCAL_RANK>``.
    Raises ``ValueError`` when ``teacher.cache_dir`` is set (a cache needs a fixed data set) or a
    stream field is bad.
    """
    import os

    from clar_rl.training import get_rank, get_world_size

    data = cfg["data"]
    teacher = cfg.get("teacher") or {}
    if teacher.get("cache_dir"):
        raise ValueError("teacher.cache_dir needs a data set on disk (data.source=disk): a stream has no fixed samples "
                         "to cache features of. Unset teacher.cache_dir, or use data.source=disk data.path=...")
    fields = dict(data.get("stream") or {})
    device, prefetch = fields.pop("device", None), fields.pop("prefetch", None)
    if fields.get("num_points") is None and data.get("num_points") is not None:
        fields["num_points"] = int(data["num_points"])
    if device is None:
        from clar_rl.envs import default_render_device

        device = default_render_device()
        if device == "cuda" and "LOCAL_RANK" in os.environ:
            device = f"cuda:{int(os.environ['LOCAL_RANK'])}"
    source = StreamingPretrainSource(StreamConfig.from_dict(fields), device=device, rank=get_rank(),
                                     world_size=get_world_size())
    stream = StreamData(source, int(cfg["optim"]["batch_size"]), prefetch=2 if prefetch is None else int(prefetch))
    return stream, source.task_records()
