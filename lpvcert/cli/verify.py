"""lpvcert verify CERT.json [--sampled] [--grid K] [--json]

Re-checks a certificate now, without trusting the solver or the file: the dense-grid check and,
by default, the proof over the whole parameter box.  Exit 0 when it verifies (proven; with
--sampled: holds on the grid), 1 when it does not (or is not proven), 2 on bad input.
"""
from __future__ import annotations

from ._common import Progress, print_json, print_verdict
from .options import add_proof_options, grid_arg, proof_budget


def add_parser(sub):
    p = sub.add_parser("verify", help="re-check a certificate without trusting the solver or the file",
                       description="Re-evaluate every certified condition in numpy on a grid denser than the "
                                   "synthesis grid and prove them over the whole parameter box; exit 0 proven "
                                   "(with --sampled: holds on the grid), 1 not verified or not proven, 2 bad input.")
    p.add_argument("certificate", help="certificate file (JSON)")
    p.add_argument("--grid", type=grid_arg, help="verification points per parameter axis (default: 3x the synthesis grid)")
    p.add_argument("--sampled", action="store_true",
                   help="the grid check only (quick; the verdict is at best 'sampled' and exits 0 when it holds)")
    add_proof_options(p)
    p.add_argument("--proof", action="store_true", help="prove over the box (the default; kept for old scripts)")
    p.add_argument("--model", metavar="MODEL.toml",
                   help="does the certificate apply to this (edited) model? Its ingredients are checked against "
                        "MODEL.toml instead of the embedded model; nothing is written")
    p.add_argument("--json", action="store_true", help="print the verdict as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def against_model(cert, model):
    """The certificate with its embedded model replaced by ``model`` (hash recomputed): what
    the verifier must check to say whether the same ingredients hold for the edited model."""
    from ..certificate import Certificate
    from ..model import spec_sha256
    data = cert.to_dict()
    data["model"] = {"name": model.name, "sha256": spec_sha256(model.spec), "spec": model.spec}
    return Certificate.from_json(data, path=cert.path, sha256=cert.sha256)


def run(args):
    from .. import methods

    say = Progress(args.quiet or args.json)
    applies = None
    if args.model:
        from ..model import load_model
        cert = methods.read(args.certificate)
        model = load_model(args.model)
        if model.type != cert.model.type or (model.n, model.m, model.n_rho) != (cert.model.n, cert.model.m,
                                                                                 cert.model.n_rho):
            from . import CLIError
            raise CLIError(f"--model {args.model}: a {model.type} model with n={model.n}, m={model.m}, "
                           f"n_rho={model.n_rho} cannot take this certificate ({cert.model.type}, n={cert.model.n}, "
                           f"m={cert.model.m}, n_rho={cert.model.n_rho})")
        applies = "the certificate's own model" if model.sha256 == cert.model_sha256 else "an edited model"
        verdict = methods.of(cert).verify(against_model(cert, model), grid=args.grid, prove=not args.sampled,
                                          proof_budget=proof_budget(args), progress=say)
    else:
        verdict = methods.verify_file(args.certificate, grid=args.grid, prove=not args.sampled,
                                      proof_budget=proof_budget(args), progress=say)
    from ..verify import PROVEN, SAMPLED
    ok = verdict.status == PROVEN or (args.sampled and verdict.status == SAMPLED)
    cert = verdict.certificate
    if args.json:
        print_json({"certificate": args.certificate, "method": cert.method, "status": verdict.status,
                    "verified": ok, "failed": verdict.failed, "model": args.model, "applies_to": applies,
                    "report": verdict.report})
    else:
        print(f"{args.certificate}: {cert.method} certificate of model '{cert.model_name}'"
              + (f", checked against {args.model} ({applies})" if args.model else ""))
        print_verdict(verdict, sampled_asked=args.sampled)
        if args.model:
            print(f"the certificate {'APPLIES' if ok else 'does NOT apply'} to {args.model}"
                  + ("" if ok else f" ({', '.join(verdict.failed) or verdict.status})"))
    return 0 if ok else 1
