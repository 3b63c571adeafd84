"""Sentence-BERT through ONNX Runtime: the embeddings of sentence-transformers, faster on CPU.

A query's text encoding is on the critical path of every answer. sentence-transformers runs
the model in eager torch; the same graph in ONNX Runtime (fused attention and layer norms, no
Python between layers) encodes a short query about twice as fast on a 2-core CPU, in float32
(no precision is traded: :data:`MIN_COSINE`).

:func:`prepare` exports a sentence-transformers folder once to the folder
``cache_dir()/models/onnx/<name>-<key>/`` (``model.onnx``: the transformer, mean pooling and
L2 normalisation in one graph; ``weights.bin``: its weights, which ONNX Runtime maps rather
than copies; ``meta.json``: the record, written last; ``key`` identifies the weights), then
checks it against sentence-transformers on :data:`PROBES` (a single text, a padded batch, a
text longer than the model's ``max_seq_length``); a copy that is not within
:data:`MIN_COSINE` is not used. The export is atomic (written in a temp folder beside, renamed
into place), so concurrent processes at worst both export. :class:`OnnxText` then needs neither torch nor sentence-transformers: the tokenizer is
the folder's ``tokenizer.json`` through ``tokenizers``, set up as sentence-transformers calls it
(truncation at ``max_seq_length``, padding to the longest text of a batch).

Only the plain architecture sentence-transformers folders of Sentence-BERT use is exported:
``Transformer -> Pooling (mean) [-> Normalize]`` (:func:`unsupported` says why another is not);
anything else stays on the torch path of :class:`clipfields.encoders.TextEncoder`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
import warnings
from importlib import util as importlib_util
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.files import atomic_write_json, fix_mode, temp_dir_beside
from clipfields.paths import cache_dir

#: Bumped when the exported graph changes; part of the cache key.
EXPORT_VERSION = 2  # 2: one folder per export, the weights as external data
MODEL_FILE, WEIGHTS_FILE, META_FILE = "model.onnx", "weights.bin", "meta.json"
#: The least cosine to sentence-transformers' output a copy must reach on every probe text.
MIN_COSINE = 0.9999
#: Texts the exported copy is checked on: short, padded together, and one past any model's
#: ``max_seq_length`` (truncation).
PROBES = (
    "tissue box",
    "a photo of a red coffee mug on the kitchen counter",
    "something to blow my nose",
    " ".join(["the quick brown fox jumps over the lazy dog"] * 60),
)
#: The module classes of the exported architecture (sentence-transformers records them by
#: import path, which moved between its versions: only the package and class name count).
_ARCH = ("Transformer", "Pooling")
_NORMALIZE = "Normalize"


def _class(module_type: str | None) -> str | None:
    parts = str(module_type or "").split(".")
    return parts[-1] if parts[0] == "sentence_transformers" else None


def available() -> bool:
    """Whether ``onnxruntime`` (to run) and ``onnx`` (to export) are installed."""
    return all(importlib_util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def _read_json(path: Path) -> dict | list:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ClipFieldsError(f"{path}: cannot read ({type(e).__name__}: {e})") from None


def unsupported(folder: Path) -> str | None:
    """Why the sentence-transformers ``folder`` cannot be exported, or None when it can."""
    folder = Path(folder)
    if not (folder / "modules.json").is_file():
        return f"{folder}: no modules.json"
    mods = _read_json(folder / "modules.json")
    types = [_class(m.get("type")) for m in mods]
    if tuple(types[:2]) != _ARCH or any(t != _NORMALIZE for t in types[2:]):
        names = [m.get("type") for m in mods]
        return f"modules {names} are not Transformer -> Pooling [-> Normalize]"
    if mods[0].get("path", "") != "":
        return "the Transformer module is not at the folder's root"
    if not (folder / "tokenizer.json").is_file():
        return "no tokenizer.json (a fast tokenizer is needed)"
    pool = _read_json(folder / mods[1]["path"] / "config.json")
    if isinstance(pool.get("pooling_mode"), str):  # sentence-transformers >= 6
        modes = {pool["pooling_mode"]}
    else:
        modes = {k.removeprefix("pooling_mode_") for k, v in pool.items()
                 if k.startswith("pooling_mode") and v}  # fmt: skip
    if modes not in ({"mean"}, {"mean_tokens"}):
        return f"pooling {sorted(modes)} is not mean pooling"
    return None


def tokenizer_settings(st) -> dict:
    """How the loaded SentenceTransformer ``st`` tokenizes (its config files' layout changed
    between versions; the loaded model is the one truth): ``max_seq_length``, ``lower``, the
    pad token and its id."""
    tok = st.tokenizer
    return {
        "max_seq_length": int(st.max_seq_length),
        "lower": bool(getattr(st[0], "do_lower_case", False)),
        "pad_token": str(tok.pad_token),
        "pad_id": int(tok.pad_token_id),
    }


def folder_key(folder: Path) -> str:
    """Identifies the weights and settings of a model ``folder`` without reading the weights:
    the names, sizes and mtimes of its files and the contents of its small JSON files."""
    folder = Path(folder)
    h = hashlib.sha256()
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        st = f.stat()
        h.update(f"{f.relative_to(folder)} {st.st_size} {st.st_mtime_ns}".encode())
        if f.suffix == ".json" and st.st_size < 1 << 16:
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _key(folder: Path) -> str:
    """The exported copy's cache key: :func:`folder_key`, the export version and onnx's major
    version."""
    from importlib.metadata import version  # not `import onnx`: ~1 s of a cold start

    tag = f"{folder_key(folder)} v{EXPORT_VERSION} onnx{version('onnx').split('.')[0]}"
    return hashlib.sha256(tag.encode()).hexdigest()[:16]


def _threads() -> int:
    """The intra-op threads: torch's count when torch is loaded (one policy for both), else the
    ``OMP_NUM_THREADS`` the user set, else the CPUs this process may use."""
    if "torch" in sys.modules:
        return int(sys.modules["torch"].get_num_threads())
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


class OnnxText:
    """An exported Sentence-BERT in ONNX Runtime.

    Args:
        folder: the sentence-transformers folder (its ``tokenizer.json``).
        model: the exported ``.onnx`` file (:func:`prepare`).
        settings: :func:`tokenizer_settings` of the model, as recorded at export.

    Attributes:
        dim: embedding size D; max_seq_length: tokens kept of a text.
    """

    def __init__(self, folder: Path, model: Path, settings: dict):
        import onnxruntime as ort

        self._setup_tokenizer(Path(folder), settings)
        so = ort.SessionOptions()
        so.intra_op_num_threads = _threads()
        so.inter_op_num_threads = 1
        # Idle intra-op threads sleep instead of spinning (as OMP_WAIT_POLICY=PASSIVE does for
        # torch): a query leaves the cores to the field search and the server's other work.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
        except Exception as e:
            raise ClipFieldsError(f"{model}: cannot load ({type(e).__name__}: {e})") from None
        self.dim = int(self.session.get_outputs()[0].shape[-1])

    def _setup_tokenizer(self, folder: Path, settings: dict) -> None:
        from tokenizers import Tokenizer

        self.max_seq_length = int(settings["max_seq_length"])
        self.lower = bool(settings["lower"])
        tok = Tokenizer.from_file(str(Path(folder) / "tokenizer.json"))
        # As sentence-transformers calls its tokenizer: longest-first truncation at the
        # model's max_seq_length, padding to the batch's longest text (tokenizer.json files
        # often carry a fixed 128-token setting that sentence-transformers overrides).
        tok.enable_truncation(max_length=self.max_seq_length)
        tok.enable_padding(pad_id=int(settings["pad_id"]), pad_token=str(settings["pad_token"]))
        self.tokenizer = tok

    def tokenize(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """``(input_ids, attention_mask)``, each ``[n,L] int64``."""
        enc = self.tokenizer.encode_batch([t.lower() if self.lower else t for t in texts])
        ids = np.array([e.ids for e in enc], dtype=np.int64)
        mask = np.array([e.attention_mask for e in enc], dtype=np.int64)
        return ids, mask

    def encode(self, texts: list[str], batch_size: int = 64) -> np.ndarray:
        """``list[str]`` (n) -> ``[n,D] float32`` L2-normalised embeddings; batches of texts of
        similar length (sorted, as sentence-transformers does), so padding stays short."""
        out = np.zeros((len(texts), self.dim), np.float32)
        order = np.argsort([-len(t) for t in texts], kind="stable")
        for s in range(0, len(texts), batch_size):
            idx = order[s : s + batch_size]
            ids, mask = self.tokenize([texts[i] for i in idx])
            out[idx] = self.session.run(None, {"input_ids": ids, "attention_mask": mask})[0]
        return out


def _export(folder: Path, tmp: Path) -> tuple[OnnxText, dict, float]:
    """Export ``folder``'s Transformer + mean pooling + L2 normalisation into the new folder
    ``tmp`` (``model.onnx``, its weights beside in ``weights.bin``: ONNX Runtime maps them
    instead of copying them, half the resident memory and a session made in a third of the
    time), checked (:func:`_check`); returns the loaded copy, its tokenizer settings and its
    least probe cosine."""
    import onnx
    import torch
    from sentence_transformers import SentenceTransformer

    st = SentenceTransformer(str(folder), device="cpu")
    bert = st[0].auto_model.eval()

    class Graph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bert = bert

        def forward(self, input_ids, attention_mask):
            h = self.bert(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
            m = attention_mask.unsqueeze(-1).to(h.dtype)
            e = (h * m).sum(1) / m.sum(1).clamp(min=1e-9)
            return torch.nn.functional.normalize(e, dim=-1)

    t = st.tokenizer(list(PROBES[:2]), padding=True, return_tensors="pt")  # a padded batch
    dyn = {0: "batch", 1: "tokens"}
    graph = tmp / "graph.onnx"
    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Graph(), (t["input_ids"], t["attention_mask"]), str(graph),
            input_names=["input_ids", "attention_mask"], output_names=["embedding"],
            dynamic_axes={"input_ids": dyn, "attention_mask": dyn, "embedding": {0: "batch"}},
            opset_version=17, dynamo=False,
        )  # fmt: skip
    onnx.save_model(onnx.load(str(graph)), str(tmp / MODEL_FILE), save_as_external_data=True,
                    all_tensors_to_one_file=True, location=WEIGHTS_FILE, size_threshold=1024)  # fmt: skip
    graph.unlink()
    reference = st.encode(list(PROBES), convert_to_numpy=True, normalize_embeddings=True)
    settings = tokenizer_settings(st)
    got = OnnxText(folder, tmp / MODEL_FILE, settings)
    return got, settings, _check(got, reference)


def _check(model: OnnxText, reference: np.ndarray) -> float:
    """The least cosine of ``model`` to ``reference`` over :data:`PROBES`, each alone and all in
    one padded batch; raises :class:`ClipFieldsError` below :data:`MIN_COSINE`."""
    alone = np.concatenate([model.encode([p]) for p in PROBES])
    batch = model.encode(list(PROBES))
    cos = float(min((alone * reference).sum(1).min(), (batch * reference).sum(1).min()))
    if not cos >= MIN_COSINE:
        raise ClipFieldsError(f"the ONNX export's cosine to sentence-transformers is {cos:.6f} "
                              f"(< {MIN_COSINE})")  # fmt: skip
    return cos


def prepare(folder: Path, name: str, *, quiet: bool = False) -> OnnxText:
    """The checked ONNX copy of the sentence-transformers ``folder`` (exported on first use).

    Raises:
        ClipFieldsError: the folder's architecture is :func:`unsupported`, the export failed or
            its output is not within :data:`MIN_COSINE` of sentence-transformers'.
    """
    folder = Path(folder)
    reason = unsupported(folder)
    if reason:
        raise ClipFieldsError(f"{name}: cannot export to ONNX: {reason}")
    out = cache_dir() / "models" / "onnx"
    dest = out / f"{name}-{_key(folder)}"
    try:
        settings = json.loads((dest / META_FILE).read_text())["tokenizer"]
    except (OSError, ValueError, KeyError):
        settings = None  # not exported yet (the record is written last), or damaged
    if settings is not None:
        try:
            return OnnxText(folder, dest / MODEL_FILE, settings)
        except ClipFieldsError:  # a damaged copy (its graph or weights): exported again
            pass
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.tmp"):  # exports interrupted an hour or more ago
        try:
            if time.time() - stale.stat().st_mtime > 3600:
                shutil.rmtree(stale, ignore_errors=True)
        except OSError:
            pass
    if not quiet:
        print(f"preparing the ONNX copy of text encoder {name} (once) in {out}", file=sys.stderr)
    t0 = time.perf_counter()
    # exported into a temp folder beside, renamed into place whole: a concurrent export that
    # loses the race discards its copy, an interrupted one leaves only a temp folder
    tmp = None
    try:
        tmp = temp_dir_beside(dest)
        got, settings, cos = _export(folder, tmp)
        import onnxruntime

        atomic_write_json(tmp / META_FILE, {
            "name": name, "source": str(folder), "export_version": EXPORT_VERSION,
            "onnxruntime": onnxruntime.__version__, "min_cosine": cos, "tokenizer": settings,
            "seconds": round(time.perf_counter() - t0, 2),
        })  # fmt: skip
        for f in tmp.iterdir():
            fix_mode(str(f))
        if dest.exists():  # a damaged copy, or another process's as good as ours: replaced
            shutil.rmtree(dest, ignore_errors=True)  # (a session that mapped it keeps its pages)
        os.rename(tmp, dest)  # the session maps weights.bin by inode: renaming is safe
        return got
    except ClipFieldsError:
        raise
    except Exception as e:
        raise ClipFieldsError(f"{name}: ONNX export failed ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200]})") from None  # fmt: skip
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


__all__ = [
    "MIN_COSINE", "PROBES", "OnnxText", "available", "folder_key", "prepare", "tokenizer_settings",
    "unsupported",
]  # fmt: skip
