"""The llm's subcommands: parse and generate, in-process or through the running service (and
add_commands, their arguments for the CLI)."""

from __future__ import annotations

import json
from pathlib import Path


def add_commands(sub, names=None) -> None:
    """Adds the llm's subcommands to the CLI's subparsers `sub`: those named, in that order (all
    when None), each naming its handler "module:function" for the CLI to import."""
    for name in names or _PARSERS:
        _PARSERS[name](sub)


def _parse_parser(sub) -> None:
    pa = sub.add_parser(
        "parse",
        help="parse one instruction into a formal goal (NL2FL)",
        description="Prints the formal goal (task type, object, parent, movable receptacle, toggle, "
        "sliced, and the dissertation's m_name/m_args) of an instruction.",
    )
    pa.add_argument("goal", help='the goal sentence, e.g. "Put a chilled apple on the table."')
    pa.add_argument("--step", action="append", default=[], help="a step-by-step instruction (repeatable)")
    pa.add_argument(
        "--scene-class",
        action="append",
        default=[],
        help="a class present in the scene, once per instance (repeatable)",
    )
    pa.add_argument("--parser", default="", help="learned (default), llm, or dissertation")
    pa.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
    pa.set_defaults(handler="llm.commands:parse")


def _generate_parser(sub) -> None:
    ge = sub.add_parser(
        "generate",
        help="generate text with the configured LLM backend, optionally constrained",
        description="Sends one prompt to the LLM backend (in-process by default) and prints the text. "
        "--json-schema FILE or --choice (repeatable) constrain the output.",
    )
    ge.add_argument("prompt")
    ge.add_argument("--system", default="", help="a system message (the prompt then goes as a chat user message)")
    ge.add_argument("--max-tokens", type=int, default=64)
    ge.add_argument("--temperature", type=float, default=0.0)
    ge.add_argument("--json-schema", metavar="FILE", help="a JSON schema the output must follow")
    ge.add_argument("--choice", action="append", default=[], help="an allowed output (repeatable)")
    ge.add_argument("--through-stack", action="store_true", help="ask the running llm service instead of in-process")
    ge.set_defaults(handler="llm.commands:generate")


_PARSERS = {"parse": _parse_parser, "generate": _generate_parser}


def language_for(args, config):
    """The in-process LanguageEngine, or the running llm service behind the same methods."""
    from .client import RemoteLanguage, local_language

    return RemoteLanguage(config.llm.target) if getattr(args, "through_stack", False) else local_language(config)


def parse(args, config) -> int:
    from google.protobuf.json_format import MessageToDict

    from ..common.contracts import Instruction

    result = language_for(args, config).parse(
        Instruction(args.goal, tuple(args.step), tuple(args.scene_class)), args.parser
    )
    goal = MessageToDict(result.goal.to_proto(), always_print_fields_with_no_presence=True)
    print(json.dumps({"goal": goal, "template": result.template}, indent=2, default=str))
    return 0


def generate(args, config) -> int:
    from ..common.pb import llm_pb2

    req = llm_pb2.GenerateRequest(max_tokens=args.max_tokens, temperature=args.temperature, choices=args.choice)
    if args.system:
        req.messages.extend(
            [
                llm_pb2.ChatMessage(role="system", content=args.system),
                llm_pb2.ChatMessage(role="user", content=args.prompt),
            ]
        )
    else:
        req.prompt = args.prompt
    if args.json_schema:
        req.json_schema = Path(args.json_schema).read_text()
    print(language_for(args, config).generate(req).text)
    return 0
