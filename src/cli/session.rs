//! `vcdn session`: an interactive counterfactual session over one episode. Commands edit the
//! inferred graph and re-roll; each re-roll streams to the viewer (or accumulates in the
//! `--save` file) as a new numbered branch. Commands come from a terminal (line editing and
//! history), or from a file or a pipe, so that a session can be replayed.

use std::io::{BufRead, IsTerminal};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use clap::Args;

use super::common::{print_errors, print_graph, InspectArgs, RecordingArgs};
use crate::data::edit::Edit;
use crate::inspect::session::Session;
use crate::io::{encode_png, write_atomic, write_json};
use crate::viz::{self, recording::Recording, snapshot};

/// Arguments of `vcdn session`.
#[derive(Debug, Args)]
#[command(after_help = HELP)]
pub struct SessionArgs {
    /// The checkpoint, source, observed frames, history and rollout length of the session.
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Read commands from this file (one per line) instead of the terminal or a pipe; the
    /// session stops at the first command that fails (exit code 1).
    #[arg(long, value_name = "FILE")]
    pub script: Option<PathBuf>,
    /// With --script: run every command even after one fails (the exit code is still 1 if
    /// any failed).
    #[arg(long, requires = "script")]
    pub keep_going: bool,
    /// Where to send the Rerun recording of the observation and every re-rolled branch (none by
    /// default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// The session's commands.
pub const HELP: &str = "Session commands:
  graph                          show the current graph (and the edits made)
  set I-J RELATION [KEY=VALUE]   edit a pair: RELATION none|spring|rod, KEY rest (spring) or length (rod)
  remove I-J                     disconnect a pair (set I-J none)
  reroll [STEPS]                 roll out under the current graph as a new branch
  branches                       list the branches: edits, error against the truth, how far each moved
  undo                           take back the last edit
  reset                          back to the inferred graph
  save PATH                      write the session (graphs, edits, branches) as JSON
  figure PATH                    write a PNG of the latest branch
  help                           this list
  quit                           end the session";

/// What the loop does after a command.
#[derive(Debug, PartialEq, Eq)]
enum Flow {
    Continue,
    Quit,
}

/// The library's session, its recording and the command language.
struct Repl {
    session: Session,
    rec: Option<Recording>,
}

impl Repl {
    /// Runs one command line; a bad command is an error the caller prints.
    fn execute(&mut self, line: &str) -> anyhow::Result<Flow> {
        let words: Vec<&str> = line.split_whitespace().collect();
        let Some((&cmd, rest)) = words.split_first() else {
            return Ok(Flow::Continue);
        };
        let s = &mut self.session;
        match (cmd, rest) {
            ("graph", []) => {
                print_graph(&s.ins.pairs_of(&s.current));
                if !s.edits.is_empty() {
                    println!("edits: {}", s.edit_strings().join(", "));
                }
            }
            ("set", [pair, relation]) => self.edit(&format!("{pair}={relation}"))?,
            ("set", [pair, relation, kv]) => self.edit(&format!("{pair}={relation}:{kv}"))?,
            ("remove", [pair]) => self.edit(&format!("{pair}=none"))?,
            ("reroll", []) => self.reroll(None)?,
            ("branches", []) => {
                println!("{}", self.branches_table());
            }
            ("reroll", [steps]) => {
                let n: usize = steps.parse().ok().filter(|n| *n > 0).with_context(|| {
                    format!("reroll: '{steps}' is not a positive number of steps")
                })?;
                self.reroll(Some(n))?
            }
            ("undo", []) => {
                s.undo()?;
                println!("undone; edits: {}", s.edit_strings().join(", "));
            }
            ("reset", []) => {
                s.reset();
                println!("back to the inferred graph");
            }
            ("save", [path]) => {
                write_json(
                    Path::new(path),
                    &serde_json::json!({
                        "source": s.ins.source.name,
                        "inferred_graph": s.ins.pairs_of(&s.base),
                        "current_graph": s.ins.pairs_of(&s.current),
                        "edits": s.edit_strings(),
                        "branches": s.branches,
                    }),
                )?;
                println!("saved the session to {path}");
            }
            ("figure", [path]) => {
                self.figure(Path::new(path))?;
                println!("wrote {path}");
            }
            ("help", []) => println!("{HELP}"),
            ("quit" | "exit", []) => return Ok(Flow::Quit),
            (
                "graph" | "set" | "remove" | "reroll" | "branches" | "undo" | "reset" | "save"
                | "figure" | "help" | "quit" | "exit",
                _,
            ) => {
                bail!("wrong arguments for '{cmd}' (type help)")
            }
            _ => bail!("unknown command '{cmd}' (type help)"),
        }
        Ok(Flow::Continue)
    }

    fn edit(&mut self, spec: &str) -> anyhow::Result<()> {
        let e = Edit::parse(spec, self.session.ins.nodes())?;
        self.session.set(e)?;
        println!("{spec}");
        Ok(())
    }

    fn reroll(&mut self, steps: Option<usize>) -> anyhow::Result<()> {
        let factual_steps = self.session.factual.rollout.means.len();
        self.session.reroll(steps)?;
        let s = &self.session;
        let all = s.all_branches();
        if let Some(r) = &self.rec {
            // The new branch is logged, and the factual one again if the re-roll lengthened
            // it; the table and the layout (one view more) are re-sent.
            let new_from = if s.factual.rollout.means.len() != factual_steps {
                0
            } else {
                all.len() - 1
            };
            viz::inspection::log_branches(&r.rec, &s.ins, &all, Some(&s.factual), new_from)?;
        }
        let branch = s.branches.last().expect("a re-roll adds a branch");
        print_errors(&[branch], Some(&s.factual));
        Ok(())
    }

    /// The branches so far (the factual one first) as a table.
    fn branches_table(&self) -> String {
        let s = &self.session;
        viz::inspection::branches_markdown(&s.all_branches(), Some(&s.factual))
    }

    fn figure(&self, path: &Path) -> anyhow::Result<()> {
        let s = &self.session;
        let b = s.branches.last().context("no branch yet: reroll first")?;
        let start_frame = b.first_frame - 1;
        let frame = &s.ins.source.frames[start_frame.min(s.ins.source.frames.len() - 1)];
        let truth = s.ins.truth(&b.rollout, None);
        let img = snapshot::rollout_snapshot(
            frame,
            4,
            s.ins.map,
            &viz::inspection::drawn(&b.graph),
            &s.ins.track.keypoints[start_frame],
            &b.rollout.means,
            truth.as_deref().filter(|_| s.edits.is_empty()),
        );
        write_atomic(path, &encode_png(&img))?;
        Ok(())
    }

    /// Runs `line`, printing its error; what the loop does next, and whether it failed.
    fn run_line(&mut self, line: &str) -> (Flow, bool) {
        match self.execute(line) {
            Ok(flow) => (flow, false),
            Err(e) => {
                println!("error: {e:#}");
                (Flow::Continue, true)
            }
        }
    }
}

/// Runs `vcdn session`.
pub fn run(args: SessionArgs) -> anyhow::Result<()> {
    // A script is read before any work, so that a missing one fails at once.
    let script = match &args.script {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the script {}", path.display()))?,
        ),
        None => None,
    };
    let session = Session::new(args.inspect.prepare()?)?;
    let rec = match args.recording.sink(None) {
        Some(sink) => {
            let (ins, all) = (&session.ins, session.all_branches());
            let r = Recording::open(&sink, "session", viz::inspection::layout(ins, &all))?;
            viz::inspection::log_observation(&r.rec, ins)?;
            viz::inspection::log_branches(&r.rec, ins, &all, Some(&session.factual), 0)?;
            Some(r)
        }
        None => None,
    };
    let mut repl = Repl { session, rec };
    let s = &repl.session;
    println!(
        "{}: graph inferred from frames {}..{}; type help for the commands\n",
        s.ins.source.name, s.ins.observe.start, s.ins.observe.end
    );
    print_graph(&s.ins.pairs_of(&s.base));
    let mut failed = 0usize;
    match &script {
        Some(text) => {
            for line in text.lines() {
                println!("> {line}");
                let (flow, bad) = repl.run_line(line);
                failed += bad as usize;
                if flow == Flow::Quit || (bad && !args.keep_going) {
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
                        if repl.run_line(&line).0 == Flow::Quit {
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
                if repl.run_line(&line).0 == Flow::Quit {
                    break;
                }
            }
        }
    }
    if let Some(r) = repl.rec {
        r.finish()?;
    }
    if failed > 0 {
        anyhow::bail!(
            "{failed} command{} of the script failed",
            if failed == 1 { "" } else { "s" }
        );
    }
    Ok(())
}
