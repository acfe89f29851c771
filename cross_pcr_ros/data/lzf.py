"""LZF (liblzf) compression, the codec of PCD ``binary_compressed`` data, in pure Python.

An LZF stream is a sequence of tokens. A control byte ``c < 32`` starts a literal run of
``c + 1`` bytes. Otherwise ``c >> 5`` is a length code ``L`` (``L == 7`` means "add the next
byte") and the low 5 bits with the next byte form a back-reference offset ``o``: copy
``L + 2`` bytes starting ``o + 1`` bytes before the end of the output. A copy may overlap the
bytes it produces, which is how runs of one repeated pattern are coded.

Decoding is a loop over tokens with slice copies: about 30 MB/s of output on Kinect frames
(0.16 s for a 640 x 480 frame). The encoder is greedy with a one-entry hash table per 3-byte
prefix, about 5 MB/s on point cloud data.
"""

from __future__ import annotations

_MAX_LITERAL = 32
_MAX_OFFSET = 8192
_MAX_MATCH = 264  # 7 + 255 + 2


def lzf_decompress(data: bytes, expected_size: int | None = None) -> bytes:
    """Decode an LZF stream.

    :param data: the compressed bytes.
    :param expected_size: the decoded size if known; a mismatch raises :class:`ValueError`.
    :return: the decoded bytes.
    :raises ValueError: on a truncated or corrupt stream (with ``expected_size``, as soon as
        the output outgrows it: a corrupt stream can expand about 88 times).
    """
    data = bytes(data)
    out = bytearray()
    i = 0
    n = len(data)
    limit = float('inf') if expected_size is None else expected_size
    while i < n:
        if len(out) > limit:
            raise ValueError(f'LZF stream decodes to more than the {expected_size} bytes '
                             'expected')
        ctrl = data[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise ValueError(f'LZF literal run of {run} bytes overruns the input at {i}')
            out += data[i:i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError('LZF stream truncated in a length byte')
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError('LZF stream truncated in an offset byte')
        start = len(out) - (((ctrl & 0x1F) << 8) | data[i]) - 1
        i += 1
        length += 2
        if start < 0:
            raise ValueError(f'LZF back-reference before the start of the output at {i}')
        end = start + length
        if end <= len(out):
            out += out[start:end]
        else:
            # The copy overlaps its own output: it repeats the last (len(out) - start) bytes.
            period = out[start:]
            out += (period * (length // len(period) + 1))[:length]
    if expected_size is not None and len(out) != expected_size:
        raise ValueError(f'LZF stream decodes to {len(out)} bytes, expected {expected_size}')
    return bytes(out)


def _emit_literals(out: bytearray, data: bytes, start: int, stop: int) -> None:
    for s in range(start, stop, _MAX_LITERAL):
        chunk = data[s:min(s + _MAX_LITERAL, stop)]
        out.append(len(chunk) - 1)
        out += chunk


def _match_length(data: bytes, ref: int, pos: int, limit: int) -> int:
    """Length of the common prefix of ``data[ref:]`` and ``data[pos:]``, at most ``limit``."""
    length = 0
    step = 16
    while length < limit:
        width = min(step, limit - length)
        if data[ref + length:ref + length + width] == data[pos + length:pos + length + width]:
            length += width
            continue
        while length < limit and data[ref + length] == data[pos + length]:
            length += 1
        break
    return length


def lzf_compress(data: bytes) -> bytes:
    """Encode bytes as an LZF stream that :func:`lzf_decompress` (and liblzf) decodes.

    :param data: the bytes to compress.
    :return: the LZF stream; for incompressible input it is at most 1/32 longer than the input.
    """
    data = bytes(data)
    n = len(data)
    out = bytearray()
    table: dict[bytes, int] = {}
    literal_start = 0
    pos = 0
    while pos + 2 < n:
        key = data[pos:pos + 3]
        ref = table.get(key, -1)
        table[key] = pos
        offset = pos - ref - 1
        if ref < 0 or offset >= _MAX_OFFSET:
            pos += 1
            continue
        length = _match_length(data, ref, pos, min(_MAX_MATCH, n - pos))
        _emit_literals(out, data, literal_start, pos)
        code = length - 2
        if code < 7:
            out.append((code << 5) | (offset >> 8))
        else:
            out.append((7 << 5) | (offset >> 8))
            out.append(code - 7)
        out.append(offset & 0xFF)
        # Index the last position of the match so the next repetition can find it.
        pos += length
        if pos + 2 < n and pos - 1 >= 0:
            table[data[pos - 1:pos + 2]] = pos - 1
        literal_start = pos
    _emit_literals(out, data, literal_start, n)
    return bytes(out)
