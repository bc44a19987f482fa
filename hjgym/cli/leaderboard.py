"""``hjgym leaderboard BOARD``: a board under leaderboards/ from its manifest."""

from __future__ import annotations

from hjgym.cli._common import executor_args, fail

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("leaderboard", help="regenerate a leaderboard from its manifest",
                       description="Run a board's manifest (leaderboards/BOARD/manifest.json) through the harness, "
                                   "resuming from its results.jsonl, and write its README.md, figures and the index "
                                   "leaderboards/README.md.")
    p.add_argument("board", help="dubins, blimp, rocket, dubins_moving, training_under_filter, rocket_verification, "
                                 "several joined by commas, all, index (only the index), or a manifest path")
    p.add_argument("--quick", action="store_true", help="the manifest's reduced settings (coarse grid, few episodes)")
    p.add_argument("--root", default="leaderboards", help="the leaderboards folder (default ./leaderboards)")
    p.add_argument("--no-figures", action="store_true", help="write no figures (no matplotlib needed)")
    p.add_argument("--format", choices=["jsonl", "parquet"], default="jsonl",
                   help="the board's raw rows: results.jsonl (default) or results.parquet (needs pyarrow)")
    p.add_argument("--recompute", action="store_true",
                   help="ignore the stored rows and run every episode again (for instance after a value "
                        "function was retrained: rows are keyed by configuration and hjgym version, not by weights); "
                        "a verification board verifies its network again (minutes of rollouts)")
    p.add_argument("--allow-code", action="append", default=[], metavar="MODULE",
                   help="let the manifest's import paths into MODULE run (repeatable): a manifest's "
                        "'module:attribute' nominals and filters are code, refused unless allowed")
    p.add_argument("--html", default=None, metavar="DIR",
                   help="then write the boards as a static web site into DIR (DIR/index.html; opens from the file "
                        "system; needs hjgym[site]); with BOARD 'index', only the site, from the stored pages")
    executor_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from hjgym._extras import MissingExtra
    from hjgym.boards.index import write_index
    from hjgym.boards.leaderboard import run_board
    from hjgym.boards.manifest import board_names, manifest_kind, manifest_path, read_manifest
    from hjgym.boards.rocket import run_verification_board
    from hjgym.boards.training import run_training_board
    from hjgym.harness.specs import SpecError
    from hjgym.harness.sweep import Blocked

    try:
        if args.html is not None:  # before any board runs: a missing extra stops the command at once
            from hjgym._extras import require

            require("site", "--html (the boards' web pages)")
        if args.board == "index":
            print(f"wrote {write_index(args.root)}")
        else:
            everything = args.board == "all"
            for board in board_names(args.root) if everything else args.board.split(","):
                path = manifest_path(board, args.root)
                kind = manifest_kind(read_manifest(path))
                if kind == "evaluate":
                    run_board(path, quick=args.quick, root=args.root, workers=args.workers, backend=args.backend,
                              address=args.address, figures=not args.no_figures, progress=not args.quiet,
                              format=args.format, recompute=args.recompute, allow_code=args.allow_code)
                elif kind == "verification":  # the stored record is reused unless --recompute
                    if args.quick:
                        if not everything:
                            raise ValueError(f"board {board!r} ({kind}) has no --quick: a verification at reduced "
                                             "settings certifies nothing")
                        print(f"leaderboard {board}: {kind}, skipped under --quick")
                    else:
                        print(f"wrote {run_verification_board(path, recompute=args.recompute)}")
                elif args.quick or args.recompute or args.no_figures:  # train-then-evaluate (hours of training)
                    flag = "--quick" if args.quick else "--recompute" if args.recompute else "--no-figures"
                    if not everything:
                        raise ValueError(f"board {board!r} ({kind}) has no {flag}: its finished runs are kept; "
                                         f"`hjgym train-board {board}` has the training board's options")
                    print(f"leaderboard {board}: {kind}, skipped under {flag}")
                else:
                    try:
                        print(f"wrote {run_training_board(path, progress=not args.quiet)}")
                    except MissingExtra as exc:  # `all` still runs the evaluate boards without the rl extra
                        if not everything:
                            raise
                        print(f"leaderboard {board}: {kind}, skipped: {exc}")
        if args.html is not None:
            from hjgym.boards.site import write_site

            site = write_site(args.root, args.html)
            for page, target, why in site.unresolved:
                print(f"warning: {page} links {target!r}: {why} (not in the site)")
            print(f"wrote {site.index} ({len(site.pages)} pages, {len(site.files)} files)")
    except (SpecError, Blocked, OSError, ValueError, ImportError) as exc:
        return fail("leaderboard", exc)
    return 0
