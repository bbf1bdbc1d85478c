"""The WebSocket messages between the page and the server, and their checks.

Page -> server (JSON text frames, at most MAX_MESSAGE_BYTES, RATE per second):
  {"type": "hello", "participant": "p0001", "key": "..."}  first: who is playing
  {"type": "keys", "keys": ["w", "left"]}    the keys held now (sent when they change);
                                             they count only between a trial's start and
                                             its end (each trial starts from none)
  {"type": "start"}                          begin the trial the page is showing
  {"type": "ping", "t": 123.4}               answered by {"type": "pong", "t": 123.4}

Server -> page:
  {"type": "welcome", "participant", "study", "count", "next"}  after a good hello
  {"type": "waiting", "index", "count", "position", "playing", "capacity"}
      every place is taken (the study's max_playing): the trial waits its turn; sent
      again when the position changes
  {"type": "loading", "index", "count", "trial"}    a trial's world is being built
  {"type": "trial", "index", "count", "trial", "world", "avatar", "camera", "state", ...}
      once per trial: the /world description (foxglove.SceneUpdate as JSON) and more
  {"type": "state", "step", "steps_left", "time_left", "eye", "yaw", "pitch", "players"}
      every control step while the trial runs
  {"type": "trial_end", "index", "score", "goals_entered", "steps", "next"}
  {"type": "done"}                           every trial is played
  {"type": "error", "code", "detail"}        a message was refused; the session goes on
                                             (codes in ERROR_CODES), except for
                                             "unauthorized" and "replaced", which close it

Every incoming message is checked against a schema with no extra fields allowed.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from goalcycle_suite.study.world import KEY_NAMES

MAX_MESSAGE_BYTES = 4096
RATE = 60.0     # messages per second, sustained
BURST = 120     # messages at once
ERROR_CODES = ("bad_json", "invalid", "too_large", "binary", "rate_limited", "no_hello",
               "unauthorized", "not_waiting", "replaced", "server")

KeyName = Literal[KEY_NAMES]  # type: ignore[valid-type]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)


class Hello(_Message):
    type: Literal["hello"]
    participant: str = Field(pattern=r"^p[0-9]{4,8}$")
    key: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")


class Keys(_Message):
    type: Literal["keys"]
    keys: list[KeyName] = Field(max_length=len(KEY_NAMES) * 2)


class Start(_Message):
    type: Literal["start"]


class Ping(_Message):
    type: Literal["ping"]
    t: float | None = Field(default=None, allow_inf_nan=False)


Message = Annotated[Union[Hello, Keys, Start, Ping], Field(discriminator="type")]
_ADAPTER = TypeAdapter(Message)


class MessageError(ValueError):
    def __init__(self, code: str, detail: str):
        super().__init__(detail)
        self.code, self.detail = code, detail

    def frame(self) -> dict:
        return error_frame(self.code, self.detail)


def error_frame(code: str, detail: str) -> dict:
    return {"type": "error", "code": code, "detail": detail}


def parse(text: str | None, data: bytes | None = None):
    """The message in a text frame, or MessageError."""
    if text is None:
        raise MessageError("binary", "binary frames are not accepted; send JSON text")
    if len(text) > MAX_MESSAGE_BYTES or len(text.encode("utf-8", "replace")) > MAX_MESSAGE_BYTES:
        raise MessageError("too_large", f"a message is at most {MAX_MESSAGE_BYTES} bytes")
    try:
        return _ADAPTER.validate_json(text)
    except ValidationError as error:
        first = error.errors(include_url=False, include_context=False, include_input=False)[0]
        if first["type"] == "json_invalid":
            raise MessageError("bad_json", "not valid JSON") from None
        where = ".".join(str(p) for p in first["loc"])
        raise MessageError("invalid", f"{where}: {first['msg']}"[:200]) from None


class TokenBucket:
    """At most `rate` messages per second on average, `burst` at once."""

    def __init__(self, rate: float = RATE, burst: int = BURST, clock=time.monotonic):
        self.rate, self.burst, self._clock = float(rate), float(burst), clock
        self._tokens, self._last = float(burst), clock()

    def take(self) -> bool:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False
