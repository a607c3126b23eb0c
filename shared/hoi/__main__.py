"""The `hoi` command's entry point (and `python -m hoi`). Importing the command takes most of a second (OpenCV,
NumPy); a Ctrl-C in that time came before `cli.main` could catch it, and Python printed its traceback."""
import sys


def main() -> int:
    try:
        from .cli import main as command

        return command()  # which catches an interrupt once the run has begun, and cleans up after it
    except KeyboardInterrupt:  # before: nothing was read or written yet
        print("hoi: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
