"""The compare mode's sessions: the pairs shown to each participant and their answers.

A pair is chosen when the page asks for the next one (:func:`next_trial`), by
:meth:`pipeline.compare.ComparePlan.choose` from the main answers stored so far (the first
``basis`` of them, in the order stored), and written as a ``compare_trials`` row before it
is shown, with ``ready_at_ms``: the time both clips will have finished playing.

The basis is the newest multiple of ``refit_every`` whose ensemble this process has finished
fitting (:class:`CompareRuntime`): a fit runs in its own thread on the committed answers, so
neither the pair's request nor any answer waits for it, and pairs are chosen from the
ensemble before until it is done. The basis is stored with the pair, so ``compare-replay``
recomputes the pair from the same answers. An answer
counts only after that (the server knows the clips' lengths from the move atlas), and only
once it is committed. The answer is saved by the database's label store
(app.services.stores: SQLite's group commit, PostgreSQL through :func:`answer`), both with
the rules here (:func:`check_answer`, :func:`answer_body`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import write_transaction
from app.models import FINISHED, CompareTrial, Comparison, Participant, utcnow
from app.rendering.atlas import MoveAtlas, check_atlas
from app.services.labels import FINISHED_DETAIL
from app.services.participants import CurrentParticipant, completion_code_of, submit_instructions
from app.services.study import RunningStudy
from pipeline.actions import ACTIONS
from pipeline.compare import Clip, ComparePlan, Comparison as Answer, Fitted, plan_for

log = logging.getLogger(__name__)

#: the 409's detail of an answer sent before both clips have finished playing
TOO_EARLY = "both videos must finish playing before an answer counts; nothing was saved"


class CompareConflict(Exception):
    """The answer is for a pair not shown, came too early, or the session is over (HTTP 409)."""


def now_ms() -> int:
    return int(time.time() * 1000)


class CompareRuntime:
    """The running study's plan and move atlas, the main answers read so far, and the ensembles fitted.

    A pair is chosen from the newest ensemble fitted (:meth:`fitted_basis`); when the stored
    answers make a newer basis due, its fit starts after the COMMIT of the transaction that
    read them (:meth:`start_due_fit`), in this runtime's one fit thread, on those committed
    answers. Why: the 5 bootstrap fits over every stored answer take 2-20 ms of CPU (2,400
    answers: 18 ms); in the SQLite writer's transaction every answer queued behind them waited
    (answer p99 3.7 s at 200 comparers, BENCHMARKS.md).
    """

    def __init__(self, rs: RunningStudy, atlas: MoveAtlas) -> None:
        self.rs = rs
        self.plan: ComparePlan = plan_for(rs.study)
        check_atlas(rs.study, atlas.manifest)
        self.atlas = atlas
        self.settings = self.plan.settings
        #: the study's main answers read so far, in id order (a stored answer never changes): the
        #: pair choice reads only the rows after the last one it has
        self._answers: list[Answer] = []
        self._last_id = 0
        self._answers_lock = threading.Lock()
        #: clip_view's answers by clip key
        self._views: dict[str, dict] = {}
        #: the newest basis fitted in this process and its ensemble (basis 0: no answer, nothing to wait for)
        self._ready: tuple[int, Fitted] = (0, self.plan.fitted([]))
        #: the basis a pair found due in the open transaction; the committed answers the next fit is for
        self._wanted = 0
        self._due: list[Answer] = []
        self._fitting = False
        self._fit_lock = threading.Lock()
        #: its thread ends when the runtime is collected (ThreadPoolExecutor's own rule)
        self._fits = ThreadPoolExecutor(max_workers=1, thread_name_prefix="compare-refit")

    def main_answers(self, db: Session, basis: int) -> list[Answer]:
        """The study's first ``basis`` main answers in the order stored (as :func:`stored_main_answers`)."""
        def fetch(after: int, limit: int) -> list[tuple]:
            return list(db.execute(_main_answers_query(self.rs.study.id).where(Comparison.id > after)
                                   .limit(limit)).all())
        return self.main_answers_from(fetch, basis)

    def main_answers_from(self, fetch: Callable[[int, int], list[tuple]], basis: int) -> list[Answer]:
        """:meth:`main_answers` read by ``fetch(after_id, limit)``: rows ``(id, choice, left, right)``
        (clips as dicts) of the main answers with ids above ``after_id``, in id order (each store's own SQL)."""
        with self._answers_lock:
            if len(self._answers) < basis:
                for answer_id, choice, left, right in fetch(self._last_id, basis - len(self._answers)):
                    self._answers.append(Answer(Clip.from_dict(left), Clip.from_dict(right), choice))
                    self._last_id = answer_id
            return self._answers[:basis]

    def forget_answers(self) -> None:
        """Drop the answers read so far: a transaction that read some of them rolled back (they are read again)."""
        with self._fit_lock:
            self._wanted = 0
        with self._answers_lock:
            self._answers, self._last_id = [], 0

    def fitted_basis(self, n_main: int, answers: Callable[[int], list[Answer]]) -> tuple[int, Fitted]:
        """(basis, its Fitted) for a pair chosen now, with ``n_main`` main answers stored: the newest fitted.

        When a newer basis is due (:meth:`ComparePlan.basis` of ``n_main``), ``answers(due)``
        reads its answers in the caller's transaction and its fit is asked for; it starts
        once that transaction has committed (:meth:`start_due_fit`). Never waits for a fit.
        """
        due = self.plan.basis(n_main)
        with self._fit_lock:
            basis, fitted = self._ready
        if due > basis:
            answers(due)
            with self._fit_lock:
                self._wanted = max(self._wanted, due)
        return basis, fitted

    def start_due_fit(self) -> None:
        """After the COMMIT of a transaction that chose a pair: fit the basis it found due, in the fit thread.

        The answers are taken now, when every answer read is committed; a fit already running
        takes them up when it ends (each fit is for the newest basis due, so bases may be skipped).
        """
        with self._fit_lock:
            wanted, self._wanted = self._wanted, 0
            with self._answers_lock:
                if len(self._due) < wanted <= len(self._answers):
                    self._due = self._answers[:wanted]
            if len(self._due) > self._ready[0] and not self._fitting:
                self._fitting = True
                self._fits.submit(self._fit)

    def _fit(self) -> None:
        """The fit thread: fit the answers due until the newest is fitted."""
        try:
            while True:
                with self._fit_lock:
                    answers = self._due
                    if len(answers) <= self._ready[0]:
                        return
                fitted = self.plan.fitted(answers)
                with self._fit_lock:
                    self._ready = (len(answers), fitted)
        except Exception:  # pairs go on with the ensemble before; the next pair's request asks again
            log.exception("compare: the ensemble's fit failed")
        finally:
            with self._fit_lock:
                self._fitting = False

    def clip_view(self, clip: Clip) -> dict:
        """What the page plays for a clip: its moves as atlas segments (URLs under /atlas), and its length.

        Built once per clip (a clip's view depends on the clip and the atlas alone): not to be changed.
        """
        view = self._views.get(clip.key)
        if view is None:
            moves = []
            cells = clip.cells(self.plan.task)
            for a, here, there in zip(clip.actions, cells, cells[1:]):
                segment = self.atlas.segment(here, a)
                moves.append({**{k: f"/atlas/{segment[k]}" for k in ("mp4", "webm", "poster")},
                              "start": segment["start"], "end": segment["end"], "from": list(here),
                              "to": list(there), "action_name": ACTIONS[a]})
            view = self._views[clip.key] = {"key": clip.key, "moves": moves,
                                            "duration_s": round(sum(m["end"] - m["start"] for m in moves), 6)}
        return view

    def watch_ms(self, left: Clip, right: Clip) -> int:
        """The longer clip's playing time (the two play side by side, at once), in ms."""
        return int(1000 * max(self.clip_view(left)["duration_s"], self.clip_view(right)["duration_s"]))


def compare_page_config(rt: CompareRuntime) -> dict:
    """The compare page's own part of its script's config (the platform record's page_identity is the route's)."""
    s = rt.settings
    check = rt.rs.study.checks.comprehension
    return {"study_id": rt.rs.study.id, "trials": rt.plan.trials, "practice_pairs": s.practice_pairs,
            "allow_equal": s.allow_equal, "allow_cant_tell": s.allow_cant_tell,
            "comprehension": check is not None}


# ---------------------------------------------------------------- the rules every store keeps
def check_answer(rt: CompareRuntime, trial: tuple | None, stored: str | None, seq: int, choice: str,
                 at_ms: int) -> bool:
    """Whether to store the answer: True for a new one, False for a retry of the stored one.

    ``trial``: the shown pair's (role, left_key, right_key, ready_at_ms), None if not shown.
    Raises ValueError (422) for a choice the study does not offer, CompareConflict (409)
    for a pair not shown, an answer before both clips have played, or another answer.
    """
    s = rt.settings
    if (choice == "equal" and not s.allow_equal) or (choice == "cant_tell" and not s.allow_cant_tell):
        raise ValueError(f"this study does not offer {choice!r}")
    if trial is None:
        raise CompareConflict(f"pair {seq} has not been shown; POST /api/compare/trial first")
    if stored is not None:
        if stored == choice:
            return False
        raise CompareConflict(f"pair {seq} was already answered {stored!r}; nothing was saved")
    if at_ms < trial[3]:
        raise CompareConflict(TOO_EARLY)
    return True


def answer_body(rt: CompareRuntime, seq: int, choice: str, answered: int) -> dict:
    """The CompareAnswerOut body after an answer is committed."""
    return {"seq": seq, "choice": choice, "answered": answered, "trials": rt.plan.trials,
            "done": answered >= rt.plan.trials}


def answer(db: Session, rt: CompareRuntime, who: CurrentParticipant, seq: int, choice: str, response_ms: int,
           serialise: Callable[[Session], None] | None = None) -> dict:
    """Store one answer through the ORM; the body. Nothing is written on a refusal.

    ``serialise(db)`` runs first in the transaction (PostgreSQL's store takes a lock there,
    so that answers commit in the order of their ids, which a pair's basis counts).
    """
    if who.status in FINISHED:
        raise CompareConflict(FINISHED_DETAIL)
    with write_transaction(db):
        if serialise is not None:
            serialise(db)
        row = db.get(CompareTrial, (who.id, seq))
        trial = None if row is None else (row.role, Clip.from_dict(row.left).key, Clip.from_dict(row.right).key,
                                          row.ready_at_ms)
        stored = db.execute(select(Comparison.choice).where(Comparison.participant_id == who.id,
                                                            Comparison.seq == seq)).scalar_one_or_none()
        if check_answer(rt, trial, stored, seq, choice, now_ms()):
            assert trial is not None  # check_answer refuses a pair not shown
            db.add(Comparison(participant_id=who.id, seq=seq, role=trial[0], left_key=trial[1], right_key=trial[2],
                              choice=choice, response_ms=response_ms, created_at=utcnow()))
            db.flush()
        answered = db.execute(select(func.count()).select_from(Comparison)
                              .where(Comparison.participant_id == who.id)).scalar_one()
    return answer_body(rt, seq, choice, answered)


# ---------------------------------------------------------------- pairs
def _main_answers_query(study_id: str):
    return (select(Comparison.id, Comparison.choice, CompareTrial.left, CompareTrial.right)
            .join(CompareTrial, (CompareTrial.participant_id == Comparison.participant_id)
                  & (CompareTrial.seq == Comparison.seq))
            .join(Participant, Participant.id == Comparison.participant_id)
            .where(Participant.study_id == study_id, Comparison.role == "main").order_by(Comparison.id))


def stored_main_answers(db: Session, study_id: str, limit: int | None = None) -> list[Answer]:
    """The study's main answers in the order stored (the first ``limit``), with their clips as shown."""
    q = _main_answers_query(study_id)
    if limit is not None:
        q = q.limit(limit)
    return [Answer(Clip.from_dict(left), Clip.from_dict(right), choice) for _id, choice, left, right in db.execute(q)]


def _count_main(db: Session, study_id: str) -> int:
    return db.execute(select(func.count()).select_from(Comparison)
                      .join(Participant, Participant.id == Comparison.participant_id)
                      .where(Participant.study_id == study_id, Comparison.role == "main")).scalar_one()


def _shown_main(db: Session, participant_id: int) -> list[tuple[str, str]]:
    rows = db.execute(select(CompareTrial.left, CompareTrial.right).where(
        CompareTrial.participant_id == participant_id, CompareTrial.role == "main").order_by(CompareTrial.seq))
    return [(Clip.from_dict(left).key, Clip.from_dict(right).key) for left, right in rows]


#: a shown pair as trial_body reads it: (seq, role, left, right, watch_ms), clips as Clip.to_dict
ShownPair = tuple[int, str, dict, dict, int]


def trial_body(rt: CompareRuntime, row: ShownPair | None, answered: int) -> dict:
    """What the page shows: the pair to answer (None once every pair is answered) and progress.

    A catch pair is shown as a plain pair: nothing public says which pairs are checks.
    """
    current = None
    if row is not None:
        seq, role, left, right, watch_ms = row
        current = {"seq": seq, "practice": role == "practice", "left": rt.clip_view(Clip.from_dict(left)),
                   "right": rt.clip_view(Clip.from_dict(right)), "watch_ms": watch_ms}
    return {"trials": rt.plan.trials, "answered": answered, "done": row is None and answered >= rt.plan.trials,
            "allow_equal": rt.settings.allow_equal, "allow_cant_tell": rt.settings.allow_cant_tell,
            "current": current}


def check_may_see_pairs(rt: CompareRuntime, status: str, comprehension_passed: bool | None) -> None:
    """CompareConflict when the session has ended or its comprehension check is not passed."""
    if status in FINISHED:
        raise CompareConflict("this session has ended")
    if rt.rs.study.checks.comprehension is not None and not comprehension_passed:
        raise CompareConflict("answer the question about the task first (POST /api/comprehension)")


def new_trial(rt: CompareRuntime, participant_id: int, seq: int, n_main: int,
              answers: Callable[[int], list[Answer]], shown_main: list[tuple[str, str]]) -> dict:
    """The ``compare_trials`` row (column: value) of the participant's ``seq``-th pair, chosen now.

    ``n_main``: the study's main answers stored; ``answers(basis)`` the first ``basis`` of them;
    ``shown_main``: the (left key, right key) of the participant's main pairs shown so far.
    The pair's basis is :meth:`CompareRuntime.fitted_basis`'s; the caller calls
    :meth:`CompareRuntime.start_due_fit` after its COMMIT.
    """
    basis, fitted = rt.fitted_basis(n_main, answers)
    pair = rt.plan.choose(participant_id, seq, answers(basis), shown_main, fitted)
    watch = rt.watch_ms(pair.left, pair.right)
    now = utcnow()
    return {"participant_id": participant_id, "seq": seq, "role": pair.role, "left": pair.left.to_dict(),
            "right": pair.right.to_dict(), "expected": pair.expected, "basis": basis, "watch_ms": watch,
            "ready_at_ms": int(now.timestamp() * 1000) + watch, "shown_at": now}


def shown_pair(row: dict) -> ShownPair:
    """The :data:`ShownPair` of a new_trial row."""
    return row["seq"], row["role"], row["left"], row["right"], row["watch_ms"]


def next_trial(db: Session, rt: CompareRuntime, who: CurrentParticipant) -> dict:
    """The pair to answer now: the one shown and not answered, else a new one (chosen and stored now).

    Raises CompareConflict when the session has ended or its comprehension check is not passed.
    """
    participant = db.get_one(Participant, who.id)
    check_may_see_pairs(rt, participant.status, participant.comprehension_passed)
    for _attempt in range(3):
        answered = db.execute(select(func.count()).select_from(Comparison)
                              .where(Comparison.participant_id == who.id)).scalar_one()
        shown = db.execute(select(func.count()).select_from(CompareTrial)
                           .where(CompareTrial.participant_id == who.id)).scalar_one()
        if shown > answered:  # the pair shown last is not answered yet: show it again
            last = db.get_one(CompareTrial, (who.id, shown - 1))
            pair: ShownPair = (last.seq, last.role, last.left, last.right, last.watch_ms)
            db.rollback()
            return trial_body(rt, pair, answered)
        if shown >= rt.plan.trials:
            db.rollback()
            return trial_body(rt, None, answered)
        values = new_trial(rt, who.id, shown, _count_main(db, rt.rs.study.id),
                           lambda basis: rt.main_answers(db, basis), _shown_main(db, who.id))
        try:
            with write_transaction(db):
                db.add(CompareTrial(**values))
        except IntegrityError:  # another process showed this participant's pair meanwhile: read it
            continue
        rt.start_due_fit()
        return trial_body(rt, shown_pair(values), answered)
    raise CompareConflict("the next pair could not be stored; try again")


def complete(db: Session, rt: CompareRuntime, who: CurrentParticipant) -> dict:
    """Mark the participant completed once every pair is answered (CompareConflict before).

    A failed catch pair (the clearly worse clip chosen) counts as the labelling mode's failed
    catch action: more than ``checks.quality.catch_max_failures`` of them end the session
    with the failed_checks outcome when the study's ``failed_checks`` names failed_catch.
    """
    answered = db.execute(select(func.count()).select_from(Comparison)
                          .where(Comparison.participant_id == who.id)).scalar_one()
    if answered < rt.plan.trials:
        raise CompareConflict(f"{answered} of {rt.plan.trials} pairs are answered; answer them all first")
    failed = db.execute(select(func.count()).select_from(Comparison).join(
        CompareTrial, (CompareTrial.participant_id == Comparison.participant_id) & (CompareTrial.seq == Comparison.seq))
        .where(Comparison.participant_id == who.id, CompareTrial.role == "catch",
               Comparison.choice != CompareTrial.expected)).scalar_one()
    rules = rt.rs.study.checks.quality
    outcome = "failed_checks" if failed > rules.catch_max_failures and "failed_catch" in rules.failed_checks \
        else "completed"
    with write_transaction(db):
        p = db.get_one(Participant, who.id)
        p.outcome = p.outcome or outcome
        p.completion_code = p.completion_code or completion_code_of(rt.rs, p.platform, p.pseudonym, p.outcome)
        if p.status == "started":
            p.status, p.completed_at = "completed", utcnow()
        code, status, platform, raw, final = p.completion_code, p.status, p.platform, dict(p.raw_ids), p.outcome
    return {"completion_code": code, "status": status,
            "submit": submit_instructions(rt.rs, platform, raw, code, final)}


# ---------------------------------------------------------------- reading what was stored
def stored_trials(db: Session, study_id: str, include_debug: bool = True) -> list[dict]:
    """Every shown pair of the study with its answer (None if unanswered), in (participant, seq) order."""
    rows = db.execute(
        select(CompareTrial, Participant.pseudonym, Participant.platform, Participant.status, Comparison.choice,
               Comparison.response_ms, Comparison.id)
        .join(Participant, Participant.id == CompareTrial.participant_id)
        .outerjoin(Comparison, (Comparison.participant_id == CompareTrial.participant_id)
                   & (Comparison.seq == CompareTrial.seq))
        .where(Participant.study_id == study_id).order_by(CompareTrial.participant_id, CompareTrial.seq)).all()
    out = []
    for trial, pseudonym, platform, status, choice, response_ms, answer_id in rows:
        if platform == "debug" and not include_debug:
            continue
        out.append({"participant": trial.participant_id, "pseudonym": pseudonym, "platform": platform,
                    "status": status, "seq": trial.seq, "role": trial.role, "left": trial.left,
                    "right": trial.right, "expected": trial.expected, "basis": trial.basis,
                    "choice": choice, "response_ms": response_ms, "answer_id": answer_id})
    return out


def replay(db: Session, rt_plan: ComparePlan, study_id: str) -> tuple[int, list[str]]:
    """Recompute every shown pair from the stored answers: (pairs checked, differences)."""
    from pipeline.compare import replay_pairs

    trials = stored_trials(db, study_id)
    return len(trials), replay_pairs(rt_plan, trials, stored_main_answers(db, study_id))


def stored_compare_studies(db: Session) -> list:
    """Every compare-mode study definition the database has run (study_meta), newest first."""
    from app.models import StudyMeta
    from pipeline.study import StudyDefinition

    out = []
    for (definition,) in db.execute(select(StudyMeta.definition).order_by(StudyMeta.created_at.desc())):
        if definition.get("compare") is not None:
            out.append(StudyDefinition.model_validate(definition))
    return out


def study_in(db: Session, study_id: str | None):
    """The compare study of the database (the one named ``study_id`` when several); ValueError if none or unclear."""
    studies = stored_compare_studies(db)
    if study_id is not None:
        studies = [s for s in studies if s.id == study_id]
    ids = sorted({s.id for s in studies})
    if not studies:
        raise ValueError("the database has no compare-mode study" + (f" {study_id!r}" if study_id else ""))
    if len(ids) > 1:
        raise ValueError(f"the database has several compare-mode studies ({', '.join(ids)}); pass --study-id")
    return studies[0]
