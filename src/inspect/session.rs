//! A counterfactual session over one inspected episode: edits of the inferred graph with undo,
//! and a numbered branch for every re-roll. The `vcdn session` command reads its commands
//! from a terminal, a file or a pipe and drives this state.

use crate::data::edit::Edit;
use crate::error::{Error, Result};
use crate::model::discovery::PairGraph;

use super::{Branch, Inspection};

/// The state of a session.
pub struct Session {
    /// The inspected episode: models, source, keypoint track and inferred graph.
    pub ins: Inspection,
    /// The inferred graph.
    pub base: PairGraph,
    /// The graph with the edits so far.
    pub current: PairGraph,
    /// The edits so far, one per pair (a later edit of a pair replaces the earlier one).
    pub edits: Vec<Edit>,
    undo: Vec<(PairGraph, Vec<Edit>)>,
    /// The rollout under the inferred graph (`factual`): what each branch's divergence is
    /// measured against; rolled out again when a re-roll asks for more steps.
    pub factual: Branch,
    /// Every re-roll, in order: `branch_1`, `branch_2`, ...
    pub branches: Vec<Branch>,
}

impl Session {
    /// A session that starts from the inferred graph of `ins`, with its factual rollout.
    pub fn new(ins: Inspection) -> Result<Self> {
        let base = ins.inferred_graph();
        let factual = ins.branch("factual", &base, None)?;
        Ok(Session {
            current: base.clone(),
            base,
            ins,
            edits: Vec::new(),
            undo: Vec::new(),
            factual,
            branches: Vec::new(),
        })
    }

    /// Applies `edit` to the current graph.
    pub fn set(&mut self, edit: Edit) -> Result<()> {
        let next = self.ins.edited(&self.current, &[edit])?;
        self.undo.push((self.current.clone(), self.edits.clone()));
        self.current = next;
        self.edits.retain(|x| (x.i, x.j) != (edit.i, edit.j));
        self.edits.push(edit);
        Ok(())
    }

    /// Takes back the last edit (or reset).
    pub fn undo(&mut self) -> Result<()> {
        let (graph, edits) = self
            .undo
            .pop()
            .ok_or_else(|| Error::invalid("nothing to undo"))?;
        self.current = graph;
        self.edits = edits;
        Ok(())
    }

    /// Back to the inferred graph (undoable).
    pub fn reset(&mut self) {
        self.undo.push((self.current.clone(), self.edits.clone()));
        self.current = self.base.clone();
        self.edits.clear();
    }

    /// Rolls out under the current graph (for `steps` frames, or as many as before) as the
    /// next numbered branch; with edits, its truth is re-simulated where the source allows.
    pub fn reroll(&mut self, steps: Option<usize>) -> Result<&Branch> {
        self.push_branch(steps)?;
        Ok(self.branches.last().expect("just pushed"))
    }

    fn push_branch(&mut self, steps: Option<usize>) -> Result<()> {
        if let Some(s) = steps {
            if s == 0 {
                return Err(Error::invalid("a re-roll needs at least 1 step"));
            }
            self.ins.steps = s;
            if s > self.factual.rollout.means.len() {
                self.factual = self.ins.branch("factual", &self.base, None)?;
            }
        }
        let truth = if self.edits.is_empty() {
            None
        } else {
            self.ins.resimulate(&self.edits)?
        };
        let name = format!("branch_{}", self.branches.len() + 1);
        let mut branch = self.ins.branch(&name, &self.current, truth.as_deref())?;
        branch.edits = self.edit_strings();
        self.branches.push(branch);
        Ok(())
    }

    /// The factual branch and every re-roll, in order.
    pub fn all_branches(&self) -> Vec<&Branch> {
        std::iter::once(&self.factual)
            .chain(&self.branches)
            .collect()
    }

    /// The edits as the grammar writes them.
    pub fn edit_strings(&self) -> Vec<String> {
        self.edits.iter().map(Edit::to_string).collect()
    }
}
