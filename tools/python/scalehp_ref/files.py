"""Reading a whole file a user named, with the engine's messages (engine/file_bytes.cpp)."""
import os


def read_file_bytes(path, what, error=ValueError):
    """The file's bytes, or `error` (a ValueError) in the engine's words: "PATH: is a directory,
    not a model file", "PATH: cannot open the image file: No such file or directory"."""
    if os.path.isdir(path):
        raise error(f"{path}: is a directory, not {'an' if what[0] in 'aeiou' else 'a'} {what}")
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise error(f"{path}: cannot open the {what}: {e.strerror}") from None
