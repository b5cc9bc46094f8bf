"""The language engine: generation, embeddings, instruction parsing and task classification in
one object, used in-process by the tools and wrapped by the llm service, so both paths run the
same code. Models load lazily (the first call that needs one), each once, thread-safely."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from prometheus_client import Counter, Histogram

from ..common.alfred import load_ontology
from ..common.config import MAX_CLASS_NAME_CHARS, Config
from ..common.contracts import Instruction, InstructionError, ParseResult
from ..common.pb import llm_pb2
from ..common.rpc import DeadlinePassed
from . import learned
from .backends import BackendError, GenerateBackend, make_backend
from .constrained import SchemaError
from .embed import Embedder
from .parsers import PARSERS, LearnedParser, Parser, check_instruction, make_parser

LLM_REQUESTS = Counter("htnlift_llm_requests_total", "llm requests", ["backend", "rpc", "outcome"])
LLM_SECONDS = Histogram(
    "htnlift_llm_request_seconds",
    "llm request latency",
    ["backend", "rpc"],
    buckets=(0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 120),
)
LLM_TOKENS = Counter("htnlift_llm_completion_tokens_total", "tokens generated", ["backend", "rpc"])
LLM_TOKENS_PER_S = Histogram(
    "htnlift_llm_tokens_per_second",
    "generation speed of a request",
    ["backend", "rpc"],
    buckets=(1, 2, 5, 10, 20, 40, 80, 160, 320, 640),
)


class LanguageEngine:
    def __init__(self, config: Config, backend: GenerateBackend | None = None) -> None:
        self.config = config
        self.cfg = config.llm
        self._backend = backend
        self._parsers: dict[str, Parser] = {}
        self._lock = threading.RLock()
        # the backend loads under a lock of its own: vLLM's minutes of compiling must not hold up
        # parsers that never generate (the learned one)
        self._backend_lock = threading.Lock()
        self._embedder: Embedder | None = None
        self._classes: frozenset[str] | None = None
        self._learned: learned.LearnedParserModel | None = None

    # components -------------------------------------------------------------------------------
    @property
    def cache_dir(self) -> Path:
        return self.config.cache_path

    @property
    def backend(self) -> GenerateBackend:
        with self._backend_lock:
            if self._backend is None:
                self._backend = make_backend(
                    self.cfg.backend,
                    self.cfg.model,
                    self.cfg.base_url,
                    self.cfg.api_key_env,
                    self.cache_dir,
                    vllm_compile=self.cfg.vllm_compile,
                )
            return self._backend

    @property
    def backend_name(self) -> str:
        return self._backend.name if self._backend is not None else self.cfg.backend

    @property
    def classes(self) -> frozenset[str]:
        if self._classes is None:
            self._classes = load_ontology(self.config.alfred_path).world_classes
        return self._classes

    def learned_model(self) -> learned.LearnedParserModel:
        with self._lock:
            if self._learned is None:
                self._learned = learned.load_learned_parser(
                    self.config.training_split,
                    self.cache_dir,
                    progress=True,
                    finetune_encoder=self.cfg.finetune_goal_encoder,
                )
            return self._learned

    def parser(self, name: str = "") -> Parser:
        """A parser by name; steps and scene classes are used whenever the instruction has them."""
        name = name or self.cfg.parser
        if name not in PARSERS:
            raise InstructionError("bad_parser", f"unknown parser {name!r}; parsers are {', '.join(PARSERS)}")
        with self._lock:
            if name not in self._parsers:
                if name == "learned":
                    self._parsers[name] = LearnedParser(self.learned_model(), self.classes)
                else:
                    self._parsers[name] = make_parser(
                        name,
                        self.config.training_split,
                        self.cache_dir,
                        self.classes,
                        generate=self._generate_for_parser,
                    )
            return self._parsers[name]

    # operations -------------------------------------------------------------------------------
    def _generate_for_parser(self, req: llm_pb2.GenerateRequest) -> llm_pb2.GenerateResponse:
        return self.generate(req, rpc="parse")

    def _check_lists(self, what: str, items: Sequence[str], max_items: int, max_chars: int) -> None:
        """A request's list within its caps (llm.max_*), checked before any of it is used."""
        if len(items) > max_items:
            raise InstructionError("too_long", f"{len(items)} {what}; the limit is {max_items} (llm config)")
        if max_chars and any(len(s) > max_chars for s in items):
            raise InstructionError("too_long", f"one of the {what} is longer than {max_chars} characters")

    def check_generate(self, req: llm_pb2.GenerateRequest) -> None:
        """Every list and size a Generate carries within llm's caps: a choice list is checked
        against every vocabulary token at each decoding step, under the generation lock, so its
        length is lock time (a million choices once held it about 90 minutes)."""
        if not req.prompt and not req.messages:
            raise InstructionError("empty", "give a prompt or chat messages")
        cfg = self.cfg
        self._check_lists("choices", req.choices, cfg.max_choices, cfg.max_choice_chars)
        self._check_lists("stop strings", req.stop, cfg.max_stop, cfg.max_stop_chars)
        self._check_lists("messages", [m.content for m in req.messages], cfg.max_messages, 0)
        # a JSON schema is bounded by the constrained compiler itself (length, depth, parts)

    def generate(self, req: llm_pb2.GenerateRequest, rpc: str = "Generate") -> llm_pb2.GenerateResponse:
        self.check_generate(req)
        if req.max_tokens > self.cfg.max_tokens_cap:
            raise InstructionError(
                "too_long", f"max_tokens {req.max_tokens} is above the cap {self.cfg.max_tokens_cap}"
            )
        size = len(req.prompt) + sum(len(m.content) for m in req.messages)
        if size > 16 * self.cfg.max_input_chars:
            raise InstructionError(
                "too_long", f"the prompt has {size} characters; the limit is {16 * self.cfg.max_input_chars}"
            )
        backend = self.backend
        t0 = time.perf_counter()
        outcome = "error"
        try:
            resp = backend.generate(req)
            outcome = "ok"
        except SchemaError:
            outcome = "bad_schema"
            raise
        except DeadlinePassed:
            outcome = "deadline"
            raise
        finally:
            dt = time.perf_counter() - t0
            LLM_REQUESTS.labels(backend.name, rpc, outcome).inc()
            LLM_SECONDS.labels(backend.name, rpc).observe(dt)
        LLM_TOKENS.labels(backend.name, rpc).inc(resp.completion_tokens)
        if resp.completion_tokens and dt > 0:
            LLM_TOKENS_PER_S.labels(backend.name, rpc).observe(resp.completion_tokens / dt)
        return resp

    def embedder(self) -> Embedder:
        with self._lock:
            if self._embedder is None:
                endpoint = None
                if self.cfg.embedder == "openai":
                    from .backends.openai import OpenAIBackend

                    endpoint = OpenAIBackend(self.cfg.base_url, self.cfg.embed_model, self.cfg.api_key_env)
                self._embedder = Embedder(self.cfg.embedder, endpoint, self.cfg.embed_model)
            return self._embedder

    def embed(self, texts: Sequence[str], instruction: str = "") -> np.ndarray:
        self._check_lists("texts", texts, self.cfg.max_embed_texts, self.cfg.max_input_chars)
        emb = self.embedder()
        with LLM_SECONDS.labels(emb.name, "Embed").time():
            out = emb(list(texts), instruction)
        LLM_REQUESTS.labels(emb.name, "Embed", "ok").inc()
        return out

    def _check_instruction(self, ins: Instruction) -> Instruction:
        self._check_lists("steps", ins.steps, self.cfg.max_steps, 0)
        self._check_lists("scene classes", ins.scene_classes, self.cfg.max_scene_classes, MAX_CLASS_NAME_CHARS)
        return check_instruction(ins, self.cfg.max_input_chars)

    def parse(self, ins: Instruction, parser: str = "") -> ParseResult:
        ins = self._check_instruction(ins)
        p = self.parser(parser)
        with LLM_SECONDS.labels(p.name, "ParseInstruction").time():
            try:
                result = p.parse(ins)
            except BackendError:
                LLM_REQUESTS.labels(p.name, "ParseInstruction", "error").inc()
                raise
        LLM_REQUESTS.labels(p.name, "ParseInstruction", "ok").inc()
        return result

    def classify(self, goal: str, steps: Sequence[str] = ()) -> tuple[str, float]:
        """The task type by the learned model's task-type classifier, and its probability."""
        ins = self._check_instruction(Instruction(goal, tuple(steps)))
        model = self.learned_model()
        P = model.probabilities([ins.goal], [ins.steps], bool(ins.steps))[0]["task_type"]
        task_type, p = max(P.items(), key=lambda kv: kv[1])
        english = learned.english_share(ins.goal, model.vocabulary)
        LLM_REQUESTS.labels("learned", "ClassifyTask", "ok").inc()
        return task_type, p * min(1.0, english / 0.6)
