"""`bcil demo`: the whole pipeline on the simulator, and a report folder a reader can check the paper against.

Stages: identify the arm, record demonstrations at mop lengths spread over tasks.mopping.MOP_RANGE, train the LSTM,
then play at 480 mm, at 530 mm, and with a change from 480 to 530 mm during the run, each beside the motion-copying
baseline that replays a demonstration made at another length. Every stage's output is a file in the report folder.

Modules: `config` (DemoConfig), `chain` (the stages, shared with `bcil evaluate`), `pipeline` (run_demo), `workers`
(the simulator processes), `analysis` (the play condition, checkpoint candidates, the paper's observations),
`report` (report.md, metrics.json, figures). """

from kinova_bcil.tasks.demo.analysis import Candidate, DemoResult, run_entry
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.demo.pipeline import run_demo

__all__ = ["Candidate", "DemoConfig", "DemoResult", "run_demo", "run_entry"]
