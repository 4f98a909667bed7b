//! `vcdn session`: an interactive counterfactual session over one episode. Commands edit the
//! inferred graph and re-roll; each re-roll streams to the viewer (or accumulates in the
//! `--save` file) as a new numbered branch. Commands come from a terminal (line editing and
//! history), or from a file or a pipe, so that a session can be replayed.

use std::io::{BufRead, IsTerminal};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use clap::Args;

use super::common::RecordingArgs;
use super::rollout::{print_errors, print_graph, write_json, BranchOut, InspectArgs, Inspection};
use crate::data::edit::Edit;
use crate::model::checkpoint::write_atomic;
use crate::model::discovery::PairGraph;
use crate::sim::generate::encode_png;
use crate::viz::{self, recording::Recording, snapshot};

/// Arguments of `vcdn session`.
#[derive(Debug, Args)]
#[command(after_help = HELP)]
pub struct SessionArgs {
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Read commands from this file (one per line) instead of the terminal or a pipe.
    #[arg(long, value_name = "FILE")]
    pub script: Option<PathBuf>,
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// The session's commands.
pub const HELP: &str = "Session commands:
  graph                          show the current graph (and the edits made)
  set I-J RELATION [KEY=VALUE]   edit a pair: RELATION none|spring|rod, KEY rest (spring) or length (rod)
  remove I-J                     disconnect a pair (set I-J none)
  reroll [STEPS]                 roll out under the current graph as a new branch
  undo                           take back the last edit
  reset                          back to the inferred graph
  save PATH                      write the session (graphs, edits, branches) as JSON
  figure PATH                    write a PNG of the latest branch
  help                           this list
  quit                           end the session";

/// What the loop does after a command.
#[derive(Debug, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Quit,
}

/// Session state.
pub struct Session {
    pub ins: Inspection,
    pub base: PairGraph,
    pub current: PairGraph,
    pub edits: Vec<Edit>,
    undo: Vec<(PairGraph, Vec<Edit>)>,
    pub branches: Vec<BranchOut>,
    rec: Option<Recording>,
}

impl Session {
    pub fn new(ins: Inspection, rec: Option<Recording>) -> anyhow::Result<Self> {
        if let Some(r) = &rec {
            ins.log_observation(&r.rec)?;
        }
        let base = PairGraph::from_inferred(&ins.inferred);
        Ok(Session {
            current: base.clone(),
            base,
            ins,
            edits: Vec::new(),
            undo: Vec::new(),
            branches: Vec::new(),
            rec,
        })
    }

    /// Runs one command line; a bad command is an error the caller prints.
    pub fn execute(&mut self, line: &str) -> anyhow::Result<Flow> {
        let words: Vec<&str> = line.split_whitespace().collect();
        let Some((&cmd, rest)) = words.split_first() else {
            return Ok(Flow::Continue);
        };
        match (cmd, rest) {
            ("graph", []) => {
                print_graph(&self.ins.pairs_of(&self.current));
                if !self.edits.is_empty() {
                    println!("edits: {}", self.edit_strings().join(", "));
                }
            }
            ("set", [pair, relation]) => self.edit(pair, relation, None)?,
            ("set", [pair, relation, kv]) => self.edit(pair, relation, Some(kv))?,
            ("remove", [pair]) => self.edit(pair, "none", None)?,
            ("reroll", []) => self.reroll(None)?,
            ("reroll", [steps]) => {
                let s: usize = steps.parse().ok().filter(|s| *s > 0).with_context(|| {
                    format!("reroll: '{steps}' is not a positive number of steps")
                })?;
                self.reroll(Some(s))?
            }
            ("undo", []) => {
                let (g, e) = self.undo.pop().context("nothing to undo")?;
                self.current = g;
                self.edits = e;
                println!("undone; edits: {}", self.edit_strings().join(", "));
            }
            ("reset", []) => {
                self.push_undo();
                self.current = self.base.clone();
                self.edits.clear();
                println!("back to the inferred graph");
            }
            ("save", [path]) => {
                self.save(Path::new(path))?;
                println!("saved the session to {path}");
            }
            ("figure", [path]) => {
                self.figure(Path::new(path))?;
                println!("wrote {path}");
            }
            ("help", []) => println!("{HELP}"),
            ("quit" | "exit", []) => return Ok(Flow::Quit),
            (
                "graph" | "set" | "remove" | "reroll" | "undo" | "reset" | "save" | "figure"
                | "help" | "quit" | "exit",
                _,
            ) => {
                bail!("wrong arguments for '{cmd}' (type help)")
            }
            _ => bail!("unknown command '{cmd}' (type help)"),
        }
        Ok(Flow::Continue)
    }

    fn push_undo(&mut self) {
        self.undo.push((self.current.clone(), self.edits.clone()));
    }

    fn edit_strings(&self) -> Vec<String> {
        self.edits
            .iter()
            .map(|e| {
                let kv = match (e.kind, e.param) {
                    (crate::data::relation::RelationKind::Spring, Some(v)) => format!(":rest={v}"),
                    (crate::data::relation::RelationKind::Rod, Some(v)) => format!(":length={v}"),
                    _ => String::new(),
                };
                format!("{}-{}={}{kv}", e.i, e.j, e.kind)
            })
            .collect()
    }

    fn edit(&mut self, pair: &str, relation: &str, kv: Option<&str>) -> anyhow::Result<()> {
        let spec = match kv {
            Some(kv) => format!("{pair}={relation}:{kv}"),
            None => format!("{pair}={relation}"),
        };
        let e = Edit::parse(&spec, self.ins.nodes())?;
        let next = self.ins.edited(&self.current, &[e])?;
        self.push_undo();
        self.current = next;
        self.edits.retain(|x| (x.i, x.j) != (e.i, e.j));
        self.edits.push(e);
        println!("{spec}");
        Ok(())
    }

    fn reroll(&mut self, steps: Option<usize>) -> anyhow::Result<()> {
        if let Some(s) = steps {
            self.ins.steps = s;
        }
        let truth = if self.edits.is_empty() {
            None
        } else {
            self.ins.resimulate(&self.edits)?
        };
        let name = format!("branch_{}", self.branches.len() + 1);
        let out = self.ins.log_branch(
            self.rec.as_ref().map(|r| &r.rec),
            &name,
            &self.current,
            truth.as_deref(),
        )?;
        print_errors(&[&out]);
        self.branches.push(out);
        Ok(())
    }

    fn save(&self, path: &Path) -> anyhow::Result<()> {
        write_json(
            path,
            &serde_json::json!({
                "source": self.ins.source.name,
                "inferred_graph": self.ins.pairs_of(&self.base),
                "current_graph": self.ins.pairs_of(&self.current),
                "edits": self.edit_strings(),
                "branches": self.branches,
            }),
        )
    }

    fn figure(&self, path: &Path) -> anyhow::Result<()> {
        let b = self
            .branches
            .last()
            .context("no branch yet: reroll first")?;
        let start_frame = b.first_frame - 1;
        let frame = &self.ins.source.frames[start_frame.min(self.ins.source.frames.len() - 1)];
        let truth = self.ins.truth(&b.rollout, None);
        let img = snapshot::rollout_snapshot(
            frame,
            4,
            self.ins.map,
            &Inspection::drawn(&b.graph),
            &self.ins.track.keypoints[start_frame],
            &b.rollout.means,
            truth.as_deref().filter(|_| self.edits.is_empty()),
        );
        write_atomic(path, &encode_png(&img))?;
        Ok(())
    }

    /// Ends the session, finishing the recording.
    pub fn finish(self) -> anyhow::Result<()> {
        if let Some(r) = self.rec {
            r.finish()?;
        }
        Ok(())
    }
}

/// Runs `vcdn session`.
pub fn run(args: SessionArgs) -> anyhow::Result<()> {
    let ins = Inspection::prepare(&args.inspect)?;
    let rec = match args.recording.sink(None) {
        Some(sink) => Some(Recording::open(
            &sink,
            "session",
            viz::blueprint::rollout(),
        )?),
        None => None,
    };
    let mut session = Session::new(ins, rec)?;
    println!(
        "{}: graph inferred from frames {}..{}; type help for the commands\n",
        session.ins.source.name, session.ins.observe.start, session.ins.observe.end
    );
    print_graph(&session.ins.pairs_of(&session.base));
    let run_line = |session: &mut Session, line: &str| -> Flow {
        match session.execute(line) {
            Ok(flow) => flow,
            Err(e) => {
                println!("error: {e:#}");
                Flow::Continue
            }
        }
    };
    match &args.script {
        Some(path) => {
            let file = std::fs::File::open(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            for line in std::io::BufReader::new(file).lines() {
                let line = line?;
                println!("> {line}");
                if run_line(&mut session, &line) == Flow::Quit {
                    break;
                }
            }
        }
        None if std::io::stdin().is_terminal() => {
            let mut editor = rustyline::DefaultEditor::new()?;
            loop {
                match editor.readline("vcdn> ") {
                    Ok(line) => {
                        let _ = editor.add_history_entry(line.as_str());
                        if run_line(&mut session, &line) == Flow::Quit {
                            break;
                        }
                    }
                    Err(
                        rustyline::error::ReadlineError::Interrupted
                        | rustyline::error::ReadlineError::Eof,
                    ) => break,
                    Err(e) => return Err(e.into()),
                }
            }
        }
        None => {
            for line in std::io::stdin().lock().lines() {
                let line = line?;
                println!("> {line}");
                if run_line(&mut session, &line) == Flow::Quit {
                    break;
                }
            }
        }
    }
    session.finish()
}
