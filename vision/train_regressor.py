"""Train the elastica regressor on a skeleton dataset (dataset 2), from scratch.

L1, MSE and Huber losses (the paper's comparison) behind one flag; fixed seeds;
tqdm progress; a resumable checkpoint after every epoch (model, optimizer,
scheduler, RNG states); CPU by default with ``--threads`` (CUDA when there and
``--device auto|cuda``); ``--arch resnet18|resnet50``; ``--max-minutes`` stops
cleanly at an epoch boundary. The shipped file is the fp16 state dict with its
metadata (vision.regressor), and a model card is written beside it.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from planning.validate import ConfigError
from vision import refine
from vision import regressor as rg
from vision.shape_dataset import dataset_kind, read_labels

STRAIGHT_K = 0.01   # below: q and the phase do not change the picture, so they carry no loss


@dataclass
class Arrays:
    x: np.ndarray       # (N, S, S) uint8
    y: np.ndarray       # (N, 4) targets
    w: np.ndarray       # (N, 4) per-target loss weights
    labels: list


def load_arrays(folder: str | Path, limit: int | None = None) -> Arrays:
    folder = Path(folder)
    if dataset_kind(folder) != "skeleton":
        raise ConfigError(f"{folder}: not a skeleton dataset (fix: make one with "
                          f"`dlo-cell dataset skeleton {folder}`)")
    labels = read_labels(folder)[:limit]
    xs, ys, ws = [], [], []
    for d in labels:
        img = cv2.imread(str(folder / d["image"]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ConfigError(f"{folder / d['image']}: unreadable image (fix: regenerate the dataset)")
        xs.append(img)
        ys.append(rg.encode(d["q"], d["k"], d["p"]))
        bent = float(d["k"]) >= STRAIGHT_K
        ws.append([float(bent), 1.0, float(bent), float(bent)])
    return Arrays(np.stack(xs), np.array(ys, np.float32), np.array(ws, np.float32), labels)


def loss_fn(name: str, delta: float = 0.1):
    if name == "l1":
        return lambda p, t: (p - t).abs()
    if name == "mse":
        return lambda p, t: (p - t) ** 2
    if name == "huber":
        return lambda p, t: torch.nn.functional.huber_loss(p, t, reduction="none", delta=delta)
    raise ConfigError(f"--loss: unknown {name!r} (fix: one of l1, mse, huber)")


def normalized_shape_error(pred: np.ndarray, y: np.ndarray, n: int = 40) -> np.ndarray:
    """Mean point distance between predicted and true unit-length arcs from the same base (per sample)."""
    pp, tt = rg.decode(pred), rg.decode(y)
    X = np.zeros((2 * len(pp), refine.NP))
    for i, (a, b) in enumerate(zip(pp, tt)):
        X[i, [refine.IK, refine.IP, refine.IQ]] = a.k, a.p, a.q
        X[len(pp) + i, [refine.IK, refine.IP, refine.IQ]] = b.k, b.p, b.q
    pts = refine.model_points(X, np.linspace(0.0, 1.0, n), 1.0)[..., :2]
    return np.mean(np.linalg.norm(pts[: len(pp)] - pts[len(pp):], axis=-1), axis=1)


def evaluate(net, data: Arrays, device, batch: int = 256) -> dict:
    net.eval()
    preds = []
    with torch.inference_mode():
        for i in range(0, len(data.x), batch):
            xb = torch.from_numpy(data.x[i:i + batch]).float().div_(255.0).unsqueeze(1).to(device)
            preds.append(net(xb).double().cpu().numpy())
    pred = np.concatenate(preds)
    pp, tt = rg.decode(pred), rg.decode(data.y)
    dk = np.array([abs(a.k - b.k) for a, b in zip(pp, tt)])
    dq = np.array([abs(a.q - b.q) for a, b in zip(pp, tt)])
    dp = np.array([min((a.p - b.p) % 1, (b.p - a.p) % 1) for a, b in zip(pp, tt)])
    bent = data.w[:, 0] > 0
    se = normalized_shape_error(pred, data.y)
    L = np.array([float(d["L"]) - (float(d["l"]) if int(d["stage"]) == 3 else 0.0) for d in data.labels])
    return {"k_mae": float(dk.mean()), "q_mae": float(dq[bent].mean()) if bent.any() else 0.0,
            "phase_mae": float(dp[bent].mean()) if bent.any() else 0.0,
            "shape_err_norm_mean": float(se.mean()), "shape_err_mm_mean": float((se * L).mean() * 1000),
            "shape_err_mm_p95": float(np.quantile(se * L, 0.95) * 1000), "n": len(pred)}


def _state(net, opt, sched, epoch, best, history):
    return {"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "epoch": epoch,
            "best": best, "history": history, "torch_rng": torch.get_rng_state(),
            "np_rng": np.random.get_state()}


def train(args) -> dict:
    """Train per ``args`` (see vision.commands.train); returns the final metrics."""
    torch.set_num_threads(int(args.threads))
    seed = int(args.seed)
    torch.manual_seed(seed)
    np.random.seed(seed)
    dev = args.device
    if dev == "auto":
        dev = "cuda" if torch.cuda.is_available() else "cpu"
    if dev == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device: cuda requested but no GPU is visible (fix: --device cpu)")
    device = torch.device(dev)
    parts = [load_arrays(d, args.limit) for d in (args.data if isinstance(args.data, (list, tuple)) else [args.data])]
    train_d = Arrays(np.concatenate([p.x for p in parts]), np.concatenate([p.y for p in parts]),
                     np.concatenate([p.w for p in parts]), [d for p in parts for d in p.labels])
    val_d = load_arrays(args.val, args.val_limit) if args.val else None
    if val_d is None:   # hold out 10 % deterministically
        n_val = max(1, len(train_d.x) // 10)
        val_d = Arrays(train_d.x[-n_val:], train_d.y[-n_val:], train_d.w[-n_val:], train_d.labels[-n_val:])
        train_d = Arrays(train_d.x[:-n_val], train_d.y[:-n_val], train_d.w[:-n_val], train_d.labels[:-n_val])
    size = int(train_d.x.shape[1])
    net = rg.build(args.arch).to(device)
    if getattr(args, "init", None):
        # fine-tuning (the paper's second stage): start from a trained regressor's weights
        init = rg.load(args.init)
        if init.arch != args.arch:
            raise ConfigError(f"--init: {args.init} is a {init.arch}, not {args.arch} (fix: --arch {init.arch})")
        net.load_state_dict(init.net.state_dict())
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps_per_epoch = math.ceil(len(train_d.x) / args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.epochs * steps_per_epoch,
                                                pct_start=0.15)
    crit = loss_fn(args.loss, args.huber_delta)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    ckpt_path = work / "last.pt"
    start_epoch, best, history = 0, math.inf, []
    if args.resume and ckpt_path.is_file():
        st = torch.load(ckpt_path, map_location=device, weights_only=False)
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        start_epoch, best, history = int(st["epoch"]), float(st["best"]), list(st["history"])
        torch.set_rng_state(st["torch_rng"])
        np.random.set_state(st["np_rng"])
        print(f"resumed from {ckpt_path} at epoch {start_epoch}")
    from tqdm import tqdm

    t_start = time.perf_counter()
    xs = torch.from_numpy(train_d.x)
    ys = torch.from_numpy(train_d.y)
    ws = torch.from_numpy(train_d.w)
    best_state = None
    for epoch in range(start_epoch, args.epochs):
        net.train()
        g = torch.Generator().manual_seed(seed * 1000 + epoch)
        perm = torch.randperm(len(xs), generator=g)
        tot, cnt = 0.0, 0
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{args.epochs}", unit="batch",
                   mininterval=2.0, disable=args.quiet)
        out_of_time = False
        for b in bar:
            if args.max_minutes and (time.perf_counter() - t_start) / 60 >= args.max_minutes:
                out_of_time = True       # stop mid-epoch: the budget is wall time, not epochs
                break
            idx = perm[b * args.batch:(b + 1) * args.batch]
            xb = xs[idx].float().div_(255.0).unsqueeze(1).to(device)
            yb, wb = ys[idx].to(device), ws[idx].to(device)
            out = net(xb)
            loss = (crit(out, yb) * wb).sum() / wb.sum().clamp(min=1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(idx)
            cnt += len(idx)
            if b % 20 == 0:
                bar.set_postfix(loss=f"{tot / cnt:.4f}")
        m = evaluate(net, val_d, device)
        m.update(epoch=epoch + 1, train_loss=tot / max(cnt, 1), minutes=(time.perf_counter() - t_start) / 60)
        history.append(m)
        if not args.quiet:
            print(json.dumps({k: round(v, 5) if isinstance(v, float) else v for k, v in m.items()}))
        if m["shape_err_norm_mean"] < best:
            best = m["shape_err_norm_mean"]
            best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        torch.save(_state(net, opt, sched, epoch + 1, best, history), ckpt_path)
        if out_of_time or (args.max_minutes and (time.perf_counter() - t_start) / 60 >= args.max_minutes):
            if epoch + 1 < args.epochs or out_of_time:
                print(f"stopping in epoch {epoch + 1}: --max-minutes {args.max_minutes} reached")
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    net = net.cpu().eval()
    final = evaluate(net, val_d, torch.device("cpu"))
    first = args.data[0] if isinstance(args.data, (list, tuple)) else args.data
    reg = rg.Regressor(net=net, arch=args.arch, img_size=size, line_px=float(_meta(first).get("line_px", 1.5)))
    meta = {"loss": args.loss, "seed": seed, "epochs_run": len(history), "train_n": len(train_d.x),
            "val_n": len(val_d.x),
            "data": ",".join(args.data) if isinstance(args.data, (list, tuple)) else str(args.data), "val": str(args.val or "10% of data"),
            "lr": args.lr, "batch": args.batch, "metrics": final, "command": getattr(args, "command_line", ""),
            "train_minutes": round((time.perf_counter() - t_start) / 60, 2), "device": dev,
            "threads": int(args.threads), "init": str(getattr(args, "init", "") or "")}
    sha = reg.save(args.out, meta)
    write_card(Path(args.out), meta, sha, history, args.arch, size)
    (work / "history.json").write_text(json.dumps(history, indent=1))
    return dict(final, sha256=sha)


def export_checkpoint(args) -> dict:
    """Write the shipped model and its card from the work folder's last.pt (e.g. after a stop)."""
    ckpt_path = Path(args.work) / "last.pt"
    if not ckpt_path.is_file():
        raise ConfigError(f"{ckpt_path}: no checkpoint (fix: train first, or give --work)")
    st = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    net = rg.build(args.arch)
    net.load_state_dict(st["net"])
    net.eval()
    val_d = load_arrays(args.val, args.val_limit) if args.val else None
    if val_d is None:
        raise ConfigError("--val: needed to export a checkpoint (fix: give the validation dataset)")
    final = evaluate(net, val_d, torch.device("cpu"))
    history = list(st["history"])
    first = args.data[0] if isinstance(args.data, (list, tuple)) else args.data
    reg = rg.Regressor(net=net, arch=args.arch, img_size=int(val_d.x.shape[1]),
                       line_px=float(_meta(first).get("line_px", 1.5)))
    n_train = sum(len(read_labels(d)) for d in (args.data if isinstance(args.data, (list, tuple)) else [args.data]))
    meta = {"loss": args.loss, "seed": int(args.seed), "epochs_run": len(history), "train_n": n_train,
            "val_n": len(val_d.x),
            "data": ",".join(args.data) if isinstance(args.data, (list, tuple)) else str(args.data),
            "val": str(args.val), "lr": args.lr, "batch": args.batch, "metrics": final,
            "command": getattr(args, "command_line", ""),
            "train_minutes": round(float(history[-1]["minutes"]) if history else 0.0, 2),
            "device": args.device, "threads": int(args.threads), "exported_from": str(ckpt_path)}
    sha = reg.save(args.out, meta)
    write_card(Path(args.out), meta, sha, history, args.arch, reg.img_size)
    return dict(final, sha256=sha)


def _meta(folder) -> dict:
    p = Path(folder) / "meta.json"
    return json.loads(p.read_text()) if p.is_file() else {}


def write_card(model_path: Path, meta: dict, sha: str, history: list, arch: str, size: int) -> Path:
    card = model_path.with_suffix(".md")
    m = meta["metrics"]
    dm = _meta(meta["data"].split(",")[0])
    lines = [
        f"# {model_path.name}: elastica regressor ({arch}, {size}x{size} px, 1 channel)",
        "",
        ("Regresses (L_arc/L~, k, sin 2pi s0/L~, cos 2pi s0/L~) from the rotated skeleton image "
        "(vision.skeleton_image); weights=None, trained from scratch; fp16 state dict."),
        "",
        f"- SHA-256: `{sha}`",
        (f"- data: `{meta['data']}` ({meta['train_n']} images; generator seed {dm.get('seed', '?')}, "
        f"{dm.get('kind', '?')} dataset of valid planner nodes), validation `{meta['val']}` ({meta['val_n']})"),
        (f"- seed: {meta['seed']}; loss: {meta['loss']}; lr {meta['lr']}, batch {meta['batch']}, "
        f"{meta['epochs_run']} epochs, {meta['train_minutes']} min on {meta['device']} ({meta['threads']} threads)"),
        f"- command: `{meta['command']}`",
        "",
        "## Validation metrics (ResNet only, before the geometric refinement)",
        "",
        f"- k MAE {m['k_mae']:.4f}; L_arc/L~ MAE {m['q_mae']:.4f}; phase s0/L~ MAE {m['phase_mae']:.4f}",
        (f"- shape error from the planned base: mean {m['shape_err_mm_mean']:.2f} mm, "
        f"p95 {m['shape_err_mm_p95']:.2f} mm ({m['n']} images)"),
        "",
        "Per epoch (val shape error mm, mean):",
        "",
        " ".join(f"{h['epoch']}: {h['shape_err_mm_mean']:.2f}" for h in history),
        "",
        "Rebuild: `" + rg.REBUILD + "`",
    ]
    card.write_text("\n".join(lines) + "\n")
    return card
